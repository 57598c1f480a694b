"""Backend options on the command line: ``--backend NAME[:KEY=VALUE,...]`` and its options.

The syntax itself — ``KEY=VALUE`` pairs read as JSON when they parse, ``NAME:KEY=VALUE,...``
specs — is the library's (:class:`nmhw.registry.BackendSpec`, ``parse_backend_options``), so
``nmhw deploy --backend-option preset=pcmlike`` and ``l2l maml report --backends
pcm:preset=pcmlike`` mean the same thing. Commands that take one backend take its options as
``--backend-option KEY=VALUE`` (repeatable, see :func:`add_backend_options`); ``--backend-config
JSON``, an older spelling of ``nmhw serve`` and ``l2l maml evaluate``, is kept as an alias.
"""

from __future__ import annotations

import argparse
import contextlib
import json
from collections.abc import Iterator
from typing import Any

from nmhw.cli.numbers import MAX_CORES
from nmhw.deploy import DeployError
from nmhw.errors import ConfigError
from nmhw.registry import BackendSpec, local_backends, parse_backend_options


def add_backend_list(parser: argparse.ArgumentParser) -> None:
    """``--backend NAME[:KEY=VALUE,...]``, repeatable, for commands that compare backends; the
    default, every registered local backend, is named in ``--help``."""
    parser.add_argument(
        "--backend",
        action="append",
        dest="backends",
        metavar="NAME[:KEY=VALUE,...]",
        help="a registered backend with its options, e.g. pcm:preset=pcmlike or "
        "remote:url=127.0.0.1:5555,token_file=token (repeatable; default: every registered "
        f"local backend, here {' '.join(local_backends())})",
    )


def backend_list(args: argparse.Namespace) -> list[tuple[str, dict[str, Any]]]:
    """The ``--backend`` specs of :func:`add_backend_list` as (name, options), in order."""
    return [BackendSpec.parse(spec) for spec in args.backends or local_backends()]


def add_backend_options(parser: argparse.ArgumentParser) -> None:
    """``--backend-option KEY=VALUE`` (repeatable) and its alias ``--backend-config JSON``."""
    parser.add_argument(
        "--backend-option",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="a backend configuration field (repeatable; VALUE is read as JSON when it parses); "
        "adds to the options of --backend NAME:KEY=VALUE,...",
    )
    parser.add_argument(
        "--backend-config",
        metavar="JSON",
        help="the same fields as one JSON object (an older spelling, kept as an alias for now)",
    )


def backend_config(args: argparse.Namespace, spec_options: dict[str, Any]) -> dict[str, Any]:
    """The backend's configuration from a command line: the spec's options, then
    ``--backend-config``, then each ``--backend-option`` (a later one wins)."""
    config = dict(spec_options)
    if args.backend_config is not None:
        try:
            given = json.loads(args.backend_config)
        except ValueError as exc:
            raise ConfigError(f"--backend-config is not JSON: {exc}") from None
        if not isinstance(given, dict):
            raise ConfigError(
                "--backend-config must be a JSON object of the backend's config fields"
            )
        config.update(given)
    return {**config, **parse_backend_options(args.backend_option, what="--backend-option")}


FLAGS = {"cores": "--cores {}", "trust_pickle": "--trust-pickle", "factory": "--model {}"}
"""The flag of each deploy parameter that an error may name as its fix (``DeployError.fix``),
in every command that deploys (``nmhw deploy``, ``l2l maml evaluate``)."""


@contextlib.contextmanager
def deploy_flag_hints() -> Iterator[None]:
    """A deploy error whose fix is a parameter names the parameter's flag too."""
    try:
        yield
    except DeployError as exc:
        if exc.fix is None or exc.fix[0] not in FLAGS:
            raise
        name, value = exc.fix
        if name == "cores" and value > MAX_CORES:
            raise type(exc)(
                f"{exc} (more than the command line's --cores allows, {MAX_CORES}: deploy from "
                "Python, or on cores with more rows and columns)",
                exc.fix,
            ) from None
        flag = FLAGS[name].format(value)
        raise type(exc)(f"{exc} (on the command line: {flag})", exc.fix) from None
