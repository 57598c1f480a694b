"""Backend options on the command line: ``KEY=VALUE`` pairs and ``NAME:KEY=VALUE,...`` specs.

One syntax for every command that names a backend, so ``nmhw deploy --backend-option
preset=pcmlike`` and ``l2l maml report --backends pcm:preset=pcmlike`` mean the same thing.
Values are read as JSON when they parse (numbers, booleans), else kept as strings.
"""

from __future__ import annotations

import json
from collections.abc import Iterable
from typing import Any

from nmhw.errors import ConfigError


def backend_options(options: Iterable[str], what: str = "--backend-option") -> dict[str, Any]:
    """``["preset=pcmlike", "adc_headroom=2"]`` → ``{"preset": "pcmlike", "adc_headroom": 2}``."""
    config: dict[str, Any] = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key:
            raise ConfigError(f"{what} {option!r}: write it as KEY=VALUE")
        try:
            config[key] = json.loads(value)
        except json.JSONDecodeError:
            config[key] = value
    return config


def backend_spec(spec: str) -> tuple[str, dict[str, Any]]:
    """``"pcm:preset=pcmlike,adc_headroom=2"`` → ``("pcm", {...})``; a bare name has no options."""
    name, _, options = spec.partition(":")
    if not name:
        raise ConfigError(f"backend {spec!r}: write it as NAME or NAME:KEY=VALUE,...")
    return name, backend_options(options.split(",") if options else [], what=f"backend {spec!r}:")


def format_backend_spec(name: str, config: dict[str, Any]) -> str:
    """The inverse of :func:`backend_spec`, for labels."""
    if not config:
        return name
    return name + ":" + ",".join(f"{k}={v}" for k, v in config.items())
