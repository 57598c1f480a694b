"""Numeric options that argparse checks itself, for every nmhw and l2l command.

A count below 1, a negative seed or a size that would not fit in memory is then a one-line usage
error naming the option before any work, not a traceback from numpy or torch after it::

    p.add_argument("--cores", type=count(MAX_CORES), default=DEFAULT_CORES)
    p.add_argument("--seed", type=SEED, default=0)
"""

from __future__ import annotations

import argparse
import math
from collections.abc import Callable

from nmhw.constants import SEED_LIMIT

MAX_CORES = 256
"""The most cores a command deploys onto (a simulated pcm core holds about 8 MiB)."""

MAX_THREADS = 1024


def integer(low: int, high: int) -> Callable[[str], int]:
    """An argparse ``type``: an integer from ``low`` to ``high``, else the option's usage error."""

    def parse(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not an integer") from None
        if not low <= value <= high:
            raise argparse.ArgumentTypeError(
                f"must be an integer from {_readable(low)} to {_readable(high)}, got {text}"
            )
        return value

    parse.__name__ = "integer"  # argparse's own messages name the type
    return parse


def _readable(n: int) -> str:
    """``1,024``; a bound of the form ``2**k - 1`` as that (seeds' ``2**63 - 1``)."""
    return f"2**{n.bit_length()} - 1" if n > 2**32 and n & (n + 1) == 0 else f"{n:,}"


def count(high: int) -> Callable[[str], int]:
    """An argparse ``type`` for how many of something: 1 to ``high``."""
    return integer(1, high)


SEED = integer(0, SEED_LIMIT - 1)
"""An argparse ``type`` for a seed."""

THREADS = count(MAX_THREADS)
"""An argparse ``type`` for ``--threads``."""


def positive_number(high: float) -> Callable[[str], float]:
    """An argparse ``type``: a finite number in (0, ``high``] (a size), else one clear error."""

    def parse(text: str) -> float:
        try:
            value = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"{text!r} is not a number") from None
        if not (math.isfinite(value) and 0 < value <= high):
            raise argparse.ArgumentTypeError(f"must be above 0 and at most {high:.15g}, got {text}")
        return value

    parse.__name__ = "number"
    return parse
