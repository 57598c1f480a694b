"""Errors of the remote link; a client sees the server's core errors as the usual nmhw classes."""

from __future__ import annotations

from typing import TYPE_CHECKING

from nmhw.errors import ConfigError, CoreInputError, NmhwError, StateError

if TYPE_CHECKING:
    from nmhw.remote.protocol import ErrorInfo


class RemoteError(NmhwError):
    """A request to an ``nmhw serve`` server failed."""


class ProtocolError(RemoteError, ValueError):
    """A message is malformed, too large, or speaks another protocol version."""


class AuthenticationError(RemoteError):
    """The bearer token is missing or wrong."""


class RemoteTimeoutError(RemoteError, TimeoutError):
    """No reply arrived in time (the server is down, unreachable, or overloaded)."""


class ServerError(RemoteError):
    """The server failed while executing a valid request; its log has the details."""


class ServerBusyError(RemoteError):
    """The server holds as many of this connection's requests as it queues; this one was not
    run. The remote backend resends it once an earlier request is answered."""


_ERROR_CODES: tuple[tuple[str, type[NmhwError]], ...] = (
    ("auth", AuthenticationError),
    ("protocol", ProtocolError),
    ("input", CoreInputError),
    ("state", StateError),
    ("config", ConfigError),
    ("busy", ServerBusyError),
)


def error_code(exc: BaseException) -> str:
    """The wire code of an exception; anything unexpected is ``internal``."""
    for code, cls in _ERROR_CODES:
        if isinstance(exc, cls):
            return code
    return "internal"


def error_from_wire(info: ErrorInfo) -> NmhwError:
    """The exception a client raises for an error reply (the same class the server's core
    raised)."""
    return dict(_ERROR_CODES).get(info.code, ServerError)(info.message)
