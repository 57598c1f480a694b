"""Structured logging that stays silent until an application configures it.

Library modules log through :func:`get_logger`: structlog event dicts carried by standard
``logging`` loggers named ``nmhw.*``. A library must not print on its own, so nothing is shown
(warnings aside, via Python's last-resort handler) until :func:`configure_logging` — called by
the CLI, or by a user's application — installs a console or JSON renderer.
"""

from __future__ import annotations

import logging
import sys

import structlog

_PROCESSORS = [
    structlog.stdlib.filter_by_level,
    structlog.stdlib.add_logger_name,
    structlog.stdlib.add_log_level,
    structlog.processors.TimeStamper(fmt="iso"),
    structlog.stdlib.ProcessorFormatter.wrap_for_formatter,
]


def get_logger(name: str) -> structlog.stdlib.BoundLogger:
    """A structured logger for module ``name`` (use ``__name__``)."""
    return structlog.wrap_logger(
        logging.getLogger(name),
        processors=_PROCESSORS,
        wrapper_class=structlog.stdlib.BoundLogger,
    )


def configure_logging(level: str = "warning", *, json: bool = False) -> None:
    """Send ``nmhw``/``l2l`` logs to stderr, human-readable or one JSON object per line.

    Tracebacks are plain text under both renderers, with the exception's message but never the
    local variables of its frames (a server's frames hold its bearer token); JSON puts the
    traceback in the ``exception`` field."""
    renderers = (
        [structlog.processors.format_exc_info, structlog.processors.JSONRenderer()]
        if json
        else [
            structlog.dev.ConsoleRenderer(
                colors=sys.stderr.isatty(), exception_formatter=structlog.dev.plain_traceback
            )
        ]
    )
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(
        structlog.stdlib.ProcessorFormatter(
            processors=[structlog.stdlib.ProcessorFormatter.remove_processors_meta, *renderers]
        )
    )
    numeric = getattr(logging, level.upper(), None)
    if not isinstance(numeric, int):
        raise ValueError(f"unknown log level {level!r}; use debug, info, warning or error")
    for name in ("nmhw", "l2l", "backends"):
        logger = logging.getLogger(name)
        logger.handlers[:] = [handler]
        logger.setLevel(numeric)
        logger.propagate = False
