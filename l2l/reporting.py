"""Pieces the generated results pages share."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from nmhw.errors import StateError


def quoted_benchmark(path: str | os.PathLike[str] | None, heading: str, intro: str) -> list[str]:
    """A page section quoting a saved benchmark output verbatim (nothing when ``path`` is None).

    Benchmarks run on demand, on an idle machine, apart from the report; the page quotes what
    they printed rather than re-measuring under the report's own load."""
    if path is None:
        return []
    text = Path(path).read_text().strip()
    return [f"## {heading}", "", intro, "", "```", text, "```", ""]


def percent_interval(fraction: float, interval: float) -> str:
    """A fraction and its 95 % interval as the pages print them: ``98.3 ± 0.2``."""
    return f"{100 * fraction:.1f} ± {100 * interval:.1f}"


def saved_numbers(path: Path, entries: type, advice: str) -> dict[str, Any]:
    """A page's saved numbers (its JSON beside it): an object whose values are all ``entries``
    (``list`` or ``dict``); a file that is not gives one line with ``advice``, not a traceback
    from the code that reads it."""
    try:
        raw = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise StateError(f"{path}: cannot read the saved numbers ({exc}); {advice}") from None
    if not isinstance(raw, dict) or not all(isinstance(v, entries) for v in raw.values()):
        raise StateError(
            f"{path}: not the saved numbers of this report (an object of "
            f"{entries.__name__}s expected); {advice}"
        )
    return raw
