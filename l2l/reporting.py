"""Pieces the generated results pages share."""

from __future__ import annotations

import os
from pathlib import Path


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
