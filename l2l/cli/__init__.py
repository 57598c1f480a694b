"""The ``l2l`` command line: ``l2l maml …``, ``l2l eprop …``, ``l2l drift …``, ``l2l demo``.

What is drawn on the terminal (rich) is drawn here and in the learners' ``cli`` modules; the
library tells progress through callbacks and returns data."""

from __future__ import annotations

import argparse
from collections.abc import Sequence

from nmhw.cli import app
from nmhw.errors import NmhwError
from nmhw.memory import keep_freed_memory, set_by_environment

COMMANDS = ["maml.cli", "eprop.cli", "drift.cli", "cli.demo"]
"""Modules of ``l2l`` whose ``register(subparsers)`` adds a subcommand."""


def build_parser() -> argparse.ArgumentParser:
    return app.build_parser(
        "l2l", "Learning-to-learn on nmhw backends.", [f"l2l.{name}" for name in COMMANDS]
    )


def main(argv: Sequence[str] | None = None) -> int:
    return app.run(
        build_parser(),
        argv,
        expected=(NmhwError, ValueError, FileNotFoundError),
        interrupted="interrupted (the last checkpoint is kept; rerun to resume)",
    )


def console_main() -> int:
    """The installed ``l2l`` command (and ``python -m l2l.cli``): :func:`main` in a process of
    its own, so it may keep freed memory for reuse (:func:`~nmhw.memory.keep_freed_memory`;
    meta-training and evaluation allocate and free the same large tensors every iteration,
    ``benchmarks/bench_eprop.py --kept-memory``). A program calling :func:`main` keeps its own
    malloc settings."""
    if not set_by_environment():
        keep_freed_memory()
    return main()
