"""Backpressure on requests a peer leaves to the workers: a count per peer, and ``busy`` past it.

The socket's thread reads every request (libzmq's ``RCVHWM`` bounds only those it has not read
yet) and hands those that change a core, or find it busy, to the workers. Unbounded, one
connection pipelining requests to a busy core would pile them all up in the server's memory; a
request past the bound is answered ``busy`` at once and not run, which is safe to resend whatever
it does (``docs/remote.md``, "Threat model and limits").
"""

from __future__ import annotations

from nmhw.remote.errors import ServerBusyError

REQUESTS_AT_WORKERS = 8
"""Per connection, at most this many requests wait for a worker or run on one. The remote
backend keeps fewer than that in flight by default (``requests_in_flight``), and resends one
answered ``busy`` once an earlier one is answered."""


class WorkerBacklog:
    """Per peer, the requests handed to the workers whose replies have not been forwarded yet.
    Used by the socket's thread alone, so it needs no lock."""

    def __init__(self, limit: int = REQUESTS_AT_WORKERS) -> None:
        self.limit = limit
        self._counts: dict[bytes, int] = {}

    def has_room(self, peer: bytes) -> bool:
        return self._counts.get(peer, 0) < self.limit

    def defer(self, room: bool) -> None:
        """None (a worker will run the request), or :class:`ServerBusyError` without ``room``."""
        if not room:
            raise ServerBusyError(
                f"this connection already has {self.limit} requests waiting for the server's "
                "workers; this one was not run: resend it once an earlier one is answered"
            )

    def add(self, peer: bytes) -> None:
        self._counts[peer] = self._counts.get(peer, 0) + 1

    def done(self, peer: bytes) -> None:
        """A worker's reply to ``peer`` was forwarded (a peer with none left is forgotten)."""
        left = self._counts.get(peer, 0) - 1
        if left > 0:
            self._counts[peer] = left
        else:
            self._counts.pop(peer, None)
