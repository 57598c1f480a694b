"""Cores behind the network: the wire protocol and the server of ``nmhw serve``.

The client side is the ``remote`` backend (a plugin like any other); this package holds what
both sides share (:mod:`~nmhw.remote.protocol`, :mod:`~nmhw.remote.keys`, the errors) and the
server (:mod:`~nmhw.remote.hosting`, :mod:`~nmhw.remote.server`, the handshake's authenticator
:mod:`~nmhw.remote.zap`), and the hostile peers its limits are tested with
(:mod:`~nmhw.remote.hostile`).
"""

from nmhw.remote.errors import (
    AuthenticationError,
    ProtocolError,
    RemoteError,
    RemoteTimeoutError,
    ServerBusyError,
    ServerError,
)
from nmhw.remote.hosting import HostedCores
from nmhw.remote.protocol import PROTOCOL_VERSION
from nmhw.remote.server import CoreServer

__all__ = [
    "PROTOCOL_VERSION",
    "AuthenticationError",
    "CoreServer",
    "HostedCores",
    "ProtocolError",
    "RemoteError",
    "RemoteTimeoutError",
    "ServerBusyError",
    "ServerError",
]
