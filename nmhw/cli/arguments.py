"""Argparse types for a torch device and an output file, checked before any work is done.

A ``--device cuda`` on a machine without CUDA, or an ``--output`` that is empty, a directory or
unwritable, is then the option's one-line usage error, not a traceback after minutes of work
(nor, for an empty path, a silent write to some default)::

    p.add_argument("--device", type=DEVICE, default="cpu")
    p.add_argument("--output", type=output_file("the report", "results.md"))
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

import torch

from nmhw.errors import StateError
from nmhw.io import check_writable


def DEVICE(text: str) -> str:  # noqa: N802 (a constant-like argparse type, as SEED and THREADS)
    """A torch device this machine has: ``cpu``, ``cuda``/``cuda:N`` with CUDA, ``mps``."""
    try:
        device = torch.device(text)
    except (RuntimeError, ValueError):
        raise argparse.ArgumentTypeError(
            f"{text!r} is not a torch device; give cpu, cuda or cuda:N"
        ) from None
    if device.type == "cuda" and not torch.cuda.is_available():
        raise argparse.ArgumentTypeError(
            f"{text}: this machine has no usable CUDA GPU (torch {torch.__version__}); give cpu"
        )
    if device.type == "cuda" and (device.index or 0) >= torch.cuda.device_count():
        raise argparse.ArgumentTypeError(
            f"{text}: this machine has {torch.cuda.device_count()} CUDA device(s)"
        )
    if device.type == "mps" and not torch.backends.mps.is_available():
        raise argparse.ArgumentTypeError(f"{text}: this machine has no usable MPS device")
    if device.type not in ("cpu", "cuda", "mps"):
        raise argparse.ArgumentTypeError(f"{text}: computing needs cpu, cuda or mps")
    return text


def output_file(what: str, example: str) -> Callable[[str], Path]:
    """An argparse ``type``: a file path that :func:`nmhw.io.check_writable` accepts
    (``example``, a file name, goes into the advice for a directory)."""

    def parse(text: str) -> Path:
        if not text.strip():
            raise argparse.ArgumentTypeError(f"is empty; give {what} a file name")
        try:
            return check_writable(text, what, example)
        except StateError as exc:
            raise argparse.ArgumentTypeError(str(exc)) from None

    parse.__name__ = "output file"
    return parse
