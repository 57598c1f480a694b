"""Whether this machine can compute on a torch device, asked before any work is done.

A core configured for ``cuda`` on a machine without CUDA would otherwise fail deep inside torch
(or, restored from a state saved on a GPU machine, at its first read) with a message about
generators or allocators that says nothing of the setting to change.
"""

from __future__ import annotations

import torch


def usable_device(text: str) -> str:
    """``text`` if it names a torch device this machine has (``cpu``, ``cuda``/``cuda:N`` with
    CUDA, ``mps``); else a ValueError that says which to give."""
    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise ValueError(f"{text!r} is not a torch device; give cpu, cuda or cuda:N") from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise ValueError(
            f"{text}: this machine has no usable CUDA GPU (torch {torch.__version__}); give cpu"
        )
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise ValueError(f"{text}: this machine has {torch.cuda.device_count()} CUDA device(s)")
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise ValueError(f"{text}: this machine has no usable MPS device")
    if device.type not in ("cpu", "cuda", "mps"):
        raise ValueError(f"{text}: computing needs cpu, cuda or mps")
    return text
