"""Authentication at the ZeroMQ handshake (ZAP, RFC 27): no token, no connection.

libzmq keeps an incomplete multipart message of an established connection in memory however
long it grows (``MAXMSGSIZE`` bounds each frame, not their count), so a peer that may finish the
handshake could make the server hold any amount before Python sees a byte. The server's socket
therefore speaks PLAIN (or CURVE) rather than NULL, and libzmq asks this handler about every
connecting peer; a peer refused here is disconnected by libzmq, and whatever it sends after its
handshake command is never read. PLAIN carries the bearer token as its password; CURVE proves a
key pair derived from the token (:func:`~nmhw.remote.keys.token_curve_keypair`).
"""

from __future__ import annotations

import hmac
import itertools
import math
import time
from collections.abc import Sequence

import zmq
import zmq.utils.z85

from nmhw.logs import get_logger
from nmhw.remote.keys import PLAIN_USERNAME, token_curve_keypair

log = get_logger(__name__)

_monitor_numbers = itertools.count()


def handshake_monitor(sock: zmq.Socket, events: int) -> zmq.Socket:
    """A PAIR socket receiving ``sock``'s handshake ``events``, at an inproc address of its own:
    pyzmq's default names it after the socket's file descriptor, which a new socket can reuse
    while libzmq still holds a closed one's monitor endpoint ("Address already in use")."""
    return sock.get_monitor_socket(
        events, addr=f"inproc://nmhw-handshake-monitor-{next(_monitor_numbers)}"
    )


ZAP_ENDPOINT = "inproc://zeromq.zap.01"
"""Where libzmq sends a context's ZAP requests (fixed by RFC 27)."""
ZAP_DOMAIN = "nmhw"
REFUSALS_LOGGED_EVERY_S = 1.0
"""Refused handshakes make at most one log line a second, which names the latest peer and
counts those refused since the last line (a second's last refusals show on the next line, if
one comes): a stranger knocking in a loop wrote 80 kB of log a second (7 GB a day)."""


class TokenAuthenticator:
    """Answers ZAP requests: a peer is let in only with the server's token."""

    def __init__(self, token: str, *, curve: bool) -> None:
        self._password = token.encode("utf-8")
        self._curve_key = zmq.utils.z85.decode(token_curve_keypair(token)[0]) if curve else None
        self._mechanism = b"CURVE" if curve else b"PLAIN"
        self._refused, self._logged_at = 0, -math.inf

    def allows(self, mechanism: bytes, credentials: Sequence[bytes]) -> bool:
        """Whether these handshake credentials carry the token (compared in constant time)."""
        if mechanism != self._mechanism:
            return False
        if self._curve_key is not None:
            return len(credentials) == 1 and hmac.compare_digest(credentials[0], self._curve_key)
        return (
            len(credentials) == 2
            and credentials[0] == PLAIN_USERNAME
            and hmac.compare_digest(credentials[1], self._password)
        )

    def reply(self, frames: Sequence[bytes]) -> list[bytes] | None:
        """The reply to one ZAP request, or None for a request too malformed to answer."""
        if len(frames) < 6 or frames[0] != b"1.0":
            return None
        request_id, address, mechanism = frames[1], frames[3], frames[5]
        if self.allows(mechanism, frames[6:]):
            return [b"1.0", request_id, b"200", b"OK", b"client", b""]
        self._refused += 1
        now = time.monotonic()
        if now - self._logged_at >= REFUSALS_LOGGED_EVERY_S:
            log.warning(
                "handshake_refused",
                peer=address.decode("ascii", "replace"),
                mechanism=mechanism.decode("ascii", "replace"),
                refused_since_last_line=self._refused,
            )
            self._refused, self._logged_at = 0, now
        return [b"1.0", request_id, b"400", b"missing or wrong bearer token", b"", b""]

    def answer(self, sock: zmq.Socket) -> None:
        """Read one request from the ZAP socket (a REP socket at :data:`ZAP_ENDPOINT`) and reply."""
        reply = self.reply(sock.recv_multipart())
        sock.send_multipart(reply or [b"1.0", b"", b"500", b"malformed ZAP request", b"", b""])
