"""Backpressure on replies a peer does not read: the bytes libzmq still holds, per peer.

A client's own I/O thread reads replies as they come, so a live client never meets the cap; it
bounds what a peer that sends requests but never reads can make the server hold
(``docs/remote.md``, "Threat model and limits").
"""

from __future__ import annotations

import zmq


class UnreadReplies:
    """Per peer, the bytes of large replies that libzmq still holds (sent, not yet written to
    the peer's TCP connection), known from pyzmq's message trackers. A reply that would take a
    peer over ``limit`` is dropped, unless nothing of that peer's is pending: one reply of any
    allowed size always goes out, and a peer that does not read holds at most ``limit`` bytes."""

    def __init__(self, limit: int) -> None:
        self.limit = limit
        self._pending: dict[bytes, list[tuple[zmq.MessageTracker, int]]] = {}

    def admit(self, peer: bytes, size: int) -> bool:
        """Whether a reply of ``size`` bytes to ``peer`` may be queued now. Forgets every reply
        libzmq has let go of, so peers that left (their replies are dropped) are forgotten too."""
        for who, replies in list(self._pending.items()):
            if still := [r for r in replies if not r[0].done]:
                self._pending[who] = still
            else:
                del self._pending[who]
        pending = self._pending.get(peer, ())
        return not pending or sum(n for _, n in pending) + size <= self.limit

    def sent(self, peer: bytes, tracker: zmq.MessageTracker, size: int) -> None:
        self._pending.setdefault(peer, []).append((tracker, size))
