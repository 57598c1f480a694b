"""Progress of a deployment's long phases, as events for a callback (``on_progress``).

The library draws nothing; a front end renders the events (``nmhw deploy`` draws a progress bar
per phase). A phase reports once when it starts (``total`` None while not yet known), then as
its work is done and as the layer it works on changes, and once more with ``finished`` set.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Literal, NamedTuple

Phase = Literal["program", "output_gains"]
"""``program``: writing the fragments (cells); ``output_gains``: measuring the output gains
(column groups, the fragments that share columns of a core)."""


class ProgressEvent(NamedTuple):
    """``done`` of ``total`` ``unit`` of a phase, on ``layer`` if it works layer by layer."""

    phase: Phase
    done: int
    total: int | None
    unit: str
    layer: str | None = None
    finished: bool = False


OnProgress = Callable[[ProgressEvent], None]
