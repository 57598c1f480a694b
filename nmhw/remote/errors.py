"""Errors of the remote link; a client sees the server's core errors as the usual nmhw classes."""

from __future__ import annotations

from nmhw.errors import NmhwError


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
