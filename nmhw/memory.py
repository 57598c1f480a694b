"""Keeping freed memory in the process for the next iteration instead of handing it back.

glibc's malloc returns every freed block above its mmap threshold (32 MiB at most) to the
kernel, so a loop that allocates and frees the same large tensors every iteration (tens of MB
each) takes a page fault and a zeroed page for every 4 KiB of them, every iteration. Told to
keep freed memory, malloc serves them from its own heap again; the process then holds its peak
heap (up to about twice the largest block it reuses) until it exits.
"""

from __future__ import annotations

import ctypes
import functools

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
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
