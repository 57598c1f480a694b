"""Argparse types for a torch device, an output file and an input file, checked before any work.

A ``--device cuda`` on a machine without CUDA, an ``--output`` that is empty, a directory or
unwritable, or an input file that is missing, is then the option's one-line usage error, not a
traceback after minutes of work (nor, for an empty path, a silent write to some default)::

    p.add_argument("--device", type=DEVICE, default="cpu")
    p.add_argument("--output", type=output_file("the report", "results.md"))
"""

from __future__ import annotations

import argparse
from collections.abc import Callable
from pathlib import Path

from nmhw.devices import usable_device
from nmhw.errors import StateError
from nmhw.io import check_writable


def DEVICE(text: str) -> str:  # noqa: N802 (a constant-like argparse type, as SEED and THREADS)
    """A torch device this machine has (:func:`nmhw.devices.usable_device`)."""
    try:
        return usable_device(text)
    except ValueError as exc:
        raise argparse.ArgumentTypeError(str(exc)) from None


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


def INPUT_FILE(text: str) -> Path:  # noqa: N802 (a constant-like argparse type, as DEVICE)
    """An existing file to read (a saved benchmark output, say), checked before any work."""
    path = Path(text)
    if not path.is_file():
        raise argparse.ArgumentTypeError(
            f"{text}: {'a directory' if path.is_dir() else 'no such file'}; give a file"
        )
    return path
