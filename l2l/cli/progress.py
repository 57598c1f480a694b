"""The training commands' progress bar: a training loop's progress callback drawn with rich."""

from __future__ import annotations

from collections.abc import Iterator
from contextlib import contextmanager

from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeRemainingColumn

from l2l.training import ProgressCallback


@contextmanager
def progress_bar(description: str, *, enabled: bool = True) -> Iterator[ProgressCallback | None]:
    """A callback that draws a bar (iterations, metrics, time left), or None if not ``enabled``.

    The bar appears at the callback's first call, so a rank that reports nothing (any but rank
    0) shows none."""
    if not enabled:
        yield None
        return
    bar = Progress(
        TextColumn("[bold]{task.description}"),
        BarColumn(),
        MofNCompleteColumn(),
        TextColumn("{task.fields[metrics]}"),
        TimeRemainingColumn(),
    )
    task = None

    def update(done: int, total: int, metrics: str) -> None:
        nonlocal task
        if task is None:
            bar.start()
            task = bar.add_task(description, total=total, completed=done, metrics=metrics)
        else:
            bar.update(task, completed=done, metrics=metrics)

    try:
        yield update
    finally:
        if task is not None:
            bar.stop()
