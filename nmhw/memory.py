"""Keeping freed memory in the process for the next iteration instead of handing it back.

glibc's malloc returns every freed block above its mmap threshold (32 MiB at most) to the
kernel, so a loop that allocates and frees the same large tensors every iteration — natural
e-prop's (T, B, 800) buffers are 72 MB at batch 90 — takes a page fault and a zeroed page for
every 4 KiB of them, every iteration (``benchmarks/bench_eprop.py --kept-memory`` measures
what that costs, side by side). Told to keep freed
memory, malloc serves those tensors from its own heap again; the process's resident size stays
at its peak instead of falling between iterations.
"""

from __future__ import annotations

import ctypes
import functools

_M_TRIM_THRESHOLD = -1
_M_MMAP_MAX = -4
_DEFAULT_TRIM_THRESHOLD = 128 * 1024
_DEFAULT_MMAP_MAX = 65536
_NEVER_TRIM = 2**31 - 1  # mallopt takes an int: free tops beyond 2 GiB still go back


@functools.cache
def _glibc() -> ctypes.CDLL | None:
    """The process's C library if it is glibc (musl and macOS have no such knobs)."""
    try:
        libc = ctypes.CDLL(None)
    except (OSError, TypeError):  # TypeError: Windows has no process-wide symbol table
        return None
    return libc if hasattr(libc, "mallopt") and hasattr(libc, "malloc_trim") else None


def keep_freed_memory(keep: bool = True) -> bool:
    """Make malloc keep freed memory for reuse (``keep``), or restore its defaults and hand
    what it kept back (``False``). Returns whether the C library took the setting (False
    where it is not glibc: nothing changes there)."""
    libc = _glibc()
    if libc is None:
        return False
    if keep:
        settings = ((_M_MMAP_MAX, 0), (_M_TRIM_THRESHOLD, _NEVER_TRIM))
    else:
        settings = ((_M_MMAP_MAX, _DEFAULT_MMAP_MAX), (_M_TRIM_THRESHOLD, _DEFAULT_TRIM_THRESHOLD))
    accepted = all(libc.mallopt(option, value) == 1 for option, value in settings)
    if not keep:
        libc.malloc_trim(0)
    return accepted
