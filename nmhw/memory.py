"""What malloc does with freed memory: keep it for the next iteration, or hand it back.

glibc's malloc returns every freed block above its mmap threshold to the kernel, and raises the
threshold (up to 32 MiB) to the size of each such block freed. A loop that allocates and frees
the same large tensors every iteration (tens of MB each) then takes a page fault and a zeroed
page for every 4 KiB of them, every iteration: told to keep freed memory
(:func:`keep_freed_memory`), malloc serves them from its own heap again, and the process holds
its peak heap (up to about twice the largest block it reuses) until it exits. A long-lived
server wants the opposite: with the threshold raised, the blocks of a peer's large requests stay
in the heaps of whichever threads served them, and the resident size grows with what peers once
sent rather than with what is held now, until :func:`trim_freed_memory` hands them back.
"""

from __future__ import annotations

import ctypes
import functools
import os
from collections.abc import Mapping

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
SET_BY_ENVIRONMENT = ("MALLOC_MMAP_MAX_", "MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_")
"""glibc's variables for these settings (and ``GLIBC_TUNABLES``): where a user set one, the
commands leave malloc as the user set it (:func:`set_by_environment`)."""
_NEVER_TRIM = 2**31 - 1  # mallopt takes an int: free tops beyond 2 GiB still go back


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    """The process's C library if it is glibc (musl and macOS have no such knobs)."""
    try:
        libc = ctypes.CDLL(None)
    except (OSError, TypeError):  # TypeError: Windows has no process-wide symbol table
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def keep_freed_memory() -> bool:
    """Make malloc keep freed memory for reuse, for the rest of the process: no block is
    mmapped, and the heap is not trimmed below 2 GiB. Returns whether the C library took both
    settings (False where it is not glibc: nothing changes there)."""
    libc = _glibc()
    if libc is None:
        return False
    accepted = [libc.mallopt(_M_MMAP_MAX, 0), libc.mallopt(_M_TRIM_THRESHOLD, _NEVER_TRIM)]
    return accepted == [1, 1]


def trim_freed_memory() -> bool:
    """Hand back to the kernel what malloc's heaps hold free now (``malloc_trim``): for a
    long-lived server after a burst of large messages. Returns whether there was a trim to
    call (False where the C library is not glibc)."""
    libc = _glibc()
    if libc is None:
        return False
    libc.malloc_trim(0)
    return True


def set_by_environment(environ: Mapping[str, str] = os.environ) -> bool:
    """Whether the environment sets glibc's malloc up (a command then leaves it alone)."""
    return "GLIBC_TUNABLES" in environ or any(name in environ for name in SET_BY_ENVIRONMENT)
