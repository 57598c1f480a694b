"""What every nmhw-style command line shares: logging options, subcommand modules, exit codes.

``nmhw`` and ``l2l`` are both built here, so their options and error handling stay the same:
an expected error prints one line ``PROG COMMAND: error: …`` and exits 1; Ctrl-C exits 130; a
reader that closes the output early (``| head``) ends the command quietly with exit code 1.
"""

from __future__ import annotations

import argparse
import importlib
import json
import math
import os
import select
import shlex
import sys
from collections.abc import Sequence
from typing import Any

from pydantic import ValidationError

from nmhw.errors import NmhwError, validation_summary
from nmhw.logs import configure_logging


def build_parser(
    prog: str, description: str, modules: Sequence[str], *, version: str | None = None
) -> argparse.ArgumentParser:
    """A parser whose subcommands are added by each module's ``register(subparsers)``."""
    parser = argparse.ArgumentParser(prog=prog, description=description)
    if version is not None:
        parser.add_argument("--version", action="version", version=f"{prog} {version}")
    parser.add_argument(
        "--log-level",
        choices=["debug", "info", "warning", "error"],
        help="default: warning; info for a command run with --no-progress "
        "(its logs are the progress)",
    )
    parser.add_argument("--log-json", action="store_true", help="logs as one JSON object per line")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")
    for name in modules:
        importlib.import_module(name).register(sub)
    return parser


def run(
    parser: argparse.ArgumentParser,
    argv: Sequence[str] | None,
    *,
    expected: tuple[type[BaseException], ...] = (NmhwError,),
    interrupted: str = "interrupted",
) -> int:
    """Parse, configure logging, run the chosen subcommand; expected errors become exit code 1."""
    args = parser.parse_args(argv)
    args.command_line = shlex.join(
        [parser.prog, *(sys.argv[1:] if argv is None else argv)]
    )  # for provenance
    level = args.log_level or ("info" if getattr(args, "no_progress", False) else "warning")
    configure_logging(level, json=args.log_json)
    try:
        code = int(args.func(args) or 0)
        sys.stdout.flush()  # a block-buffered stdout meets a closed pipe here, not at exit
        return code
    except ValidationError as exc:  # a command's options checked by a pydantic model
        message = f"invalid {exc.title}: {validation_summary(exc)}"
        print(f"{parser.prog} {args.command}: error: {message}", file=sys.stderr)
        return 1
    except expected as exc:
        print(f"{parser.prog} {args.command}: error: {exc}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"{parser.prog} {args.command}: {interrupted}", file=sys.stderr)
        return 130
    except BrokenPipeError:
        if not _output_closed():
            raise  # another pipe or socket broke: a real error
        # the reader left (`| head`): stop quietly, as Unix tools do; the exit's flush must not
        # fail again, and 1 is what Python's documentation suggests and rich's console returns
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


def json_text(obj: Any) -> str:
    """``obj`` as the JSON a command prints: standard JSON that other tools read, so a float
    that is not finite (a 95 % interval over one task) is ``null``, not a bare ``NaN``."""
    return json.dumps(_finite(obj), indent=2)


def _finite(obj: Any) -> Any:
    if isinstance(obj, float) and not math.isfinite(obj):
        return None
    if isinstance(obj, dict):
        return {k: _finite(v) for k, v in obj.items()}
    if isinstance(obj, (list, tuple)):
        return [_finite(v) for v in obj]
    return obj


def _output_closed() -> bool:
    """Whether nobody reads stdout any more (a pipe whose reader has exited polls as an error)."""
    try:
        poller = select.poll()
        poller.register(sys.stdout.fileno(), select.POLLOUT)
        return any(events & (select.POLLERR | select.POLLHUP) for _, events in poller.poll(0))
    except (AttributeError, OSError, ValueError):  # no poll() here: take the error as stdout's
        return True
