"""Timing shared by the benchmarks: medians of calls run in alternating blocks.

Strictly alternating single calls (a, b, a, b, …) charge each call for the state the other one
left behind: cache lines it evicted, a server process it let fall asleep. Blocks of ``BLOCK``
calls in a row, after one untimed warm-up call, time each the way a program that uses it runs
it, while alternating the blocks still lets machine load hit all alike.
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable, Sequence

BLOCK = 10


def block_medians(calls: Sequence[Callable[[], object]], repeats: int) -> list[float]:
    """Median seconds per call of each callable over ``repeats`` timed calls (rounded down to
    whole blocks, at least one), the callables taking turns block by block."""
    for call in calls:
        call()
    times: list[list[float]] = [[] for _ in calls]
    for _ in range(max(1, repeats // BLOCK)):
        for call, samples in zip(calls, times, strict=True):
            call()  # untimed: wakes what the other callables' blocks let go cold
            for _ in range(BLOCK):
                t0 = time.perf_counter()
                call()
                samples.append(time.perf_counter() - t0)
    return [statistics.median(samples) for samples in times]
