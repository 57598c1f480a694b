"""One client link to an ``nmhw serve`` server: deadlines, retries, reconnection.

A DEALER socket sends each request with a fresh id and waits up to ``timeout_s`` for the reply
with that id. After a timeout the socket is closed and a new one made — whatever a dead or
restarted server left queued is dropped — and idempotent operations (``IDEMPOTENT_OPS``) are sent
again, up to ``retries`` times; one that changes the core is never resent, since the server may
have applied it. libzmq reconnects on its own, so a restarted server is reached by the next try.
A request the server answers ``busy`` (it holds as many of this connection's as it queues) was
not run, whatever it does: it is resent once an earlier one is answered, within the same deadline.

The token is also the handshake's credential (:mod:`nmhw.remote.zap`): the PLAIN password, or
with CURVE a key pair derived from it. Until a socket's handshake has succeeded, its replies (and,
when a refusal took the socket's pipe before the first send, room to send) are awaited together
with its monitor's events, so a refused token is an
:class:`~nmhw.remote.errors.AuthenticationError` at once rather than a timeout.
"""

from __future__ import annotations

import itertools
import secrets
import threading
import time
from collections.abc import Sequence
from typing import Any

import zmq
import zmq.utils.monitor

from nmhw.logs import get_logger
from nmhw.remote.errors import (
    AuthenticationError,
    ProtocolError,
    RemoteTimeoutError,
    error_from_wire,
)
from nmhw.remote.keys import PLAIN_USERNAME, token_curve_keypair
from nmhw.remote.protocol import (
    COPY_BELOW_BYTES,
    DEFAULT_MAX_MESSAGE_BYTES,
    IDEMPOTENT_OPS,
    PROTOCOL_VERSION,
    Reply,
    check_frames,
    decode_arrays,
    decode_tree,
    pack,
    parse_header,
    read_header,
    validate,
)
from nmhw.remote.zap import handshake_monitor

log = get_logger(__name__)

BUSY_PAUSE_S = 0.01
"""Wait before resending a request answered ``busy`` when no other of ours is on its way."""

BUSY_RESEND_RESERVE = 0.25
"""A request answered ``busy`` is resent only while this share of ``timeout_s`` is left for its
reply; past it the client raises ``ServerBusyError`` at once. Resent with only milliseconds left,
its reply could miss the deadline, and a timeout cannot say whether it ran. (A resent request
that takes longer than what is left to run still times out.)"""


class Connection:
    """Requests to one server; thread-safe (one caller's requests in flight at a time)."""

    def __init__(
        self,
        url: str,
        *,
        token: str | None,
        timeout_s: float,
        retries: int,
        server_public_key: bytes | None = None,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
    ) -> None:
        self.url = url
        self.timeout_s = timeout_s
        self.retries = retries
        self.max_message_bytes = max_message_bytes
        if not token:
            raise AuthenticationError(
                f"no bearer token for {url}: give the server's token (token or token_file)"
            )
        self._token = token
        self._server_public_key = server_public_key
        self._context = zmq.Context.instance()
        self._ids = itertools.count(secrets.randbelow(1 << 31))
        self._lock = threading.Lock()
        self._monitor: zmq.Socket | None = None
        self._socket: zmq.Socket | None = self._new_socket()

    def _new_socket(self) -> zmq.Socket:
        self._close_monitor()
        sock = self._context.socket(zmq.DEALER)
        sock.linger = 0
        sock.copy_threshold = COPY_BELOW_BYTES
        sock.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        if self.url.startswith("tcp://["):
            sock.ipv6 = True
        if self._server_public_key is not None:
            sock.curve_serverkey = self._server_public_key
            sock.curve_publickey, sock.curve_secretkey = token_curve_keypair(self._token)
        else:
            sock.plain_username, sock.plain_password = PLAIN_USERNAME, self._token.encode("utf-8")
        sock.rcvtimeo = max(1, int(self.timeout_s * 1000))
        self._monitor = handshake_monitor(
            sock, zmq.EVENT_HANDSHAKE_SUCCEEDED | zmq.EVENT_HANDSHAKE_FAILED_AUTH
        )
        sock.connect(self.url)
        return sock

    def _close_monitor(self) -> None:
        if self._monitor is not None:
            self._monitor.close()
            self._monitor = None

    def _await(self, sock: zmq.Socket, event: int, deadline: float) -> bool:
        """Wait until ``sock`` is ready for ``event`` (``zmq.POLLIN``: a reply; ``zmq.POLLOUT``:
        room to send, which a refused handshake takes away with its pipe); False on a timeout.
        Until the handshake has succeeded its monitor is watched too, and a refused token
        raises :class:`AuthenticationError`."""
        poller = zmq.Poller()
        poller.register(sock, event)
        if self._monitor is not None:
            poller.register(self._monitor, zmq.POLLIN)
        while True:
            ready = dict(poller.poll(max(0, int((deadline - time.monotonic()) * 1000))))
            if not ready:
                return False
            if self._monitor is None or self._monitor not in ready:
                return True
            if zmq.utils.monitor.recv_monitor_message(self._monitor)["event"] == (
                zmq.EVENT_HANDSHAKE_FAILED_AUTH
            ):
                raise AuthenticationError(
                    f"{self.url} refused the bearer token at the handshake; pass the token the "
                    "server was started with"
                )
            poller.unregister(self._monitor)
            sock.disable_monitor()
            self._close_monitor()

    def call(
        self,
        op: str,
        *,
        core: int | None = None,
        args: dict[str, Any] | None = None,
        arrays: tuple[Any, ...] = (),
    ) -> Any:
        """Send one request and return its decoded result; raises the server's error if it
        refused."""
        return self.call_many(op, [(args, arrays)], core=core)[0]

    def call_many(
        self,
        op: str,
        requests: Sequence[tuple[dict[str, Any] | None, tuple[Any, ...]]],
        *,
        core: int | None = None,
        window: int = 1,
    ) -> list[Any]:
        """Requests of one op, given as ``(args, arrays)``, with up to ``window`` of them awaiting
        their replies at once, so the round trips overlap; the decoded results, in order.

        After a timeout only the requests still unanswered are resent (idempotent ops only). The
        first error reply raises its error; replies still on their way are dropped as stale
        later."""
        if window > 1 and op not in IDEMPOTENT_OPS:
            raise ValueError(
                f"only idempotent operations may overlap; {op!r} changes the core: window=1"
            )
        messages = [self._message(op, core, args or {}, arrays) for args, arrays in requests]
        attempts = 1 + (self.retries if op in IDEMPOTENT_OPS else 0)
        replies: dict[int | None, tuple[Reply, list[Any]]] = {}
        with self._lock:
            if self._socket is None:
                raise RuntimeError(f"the connection to {self.url} is closed")
            for attempt in range(1, attempts + 1):
                if self._exchange(messages, replies, window):
                    break
                log.warning(
                    "remote_timeout",
                    url=self.url,
                    op=op,
                    attempt=attempt,
                    of=attempts,
                    answered=len(replies),
                    of_requests=len(messages),
                )
                self._socket.close()
                self._socket = self._new_socket()
            else:
                raise RemoteTimeoutError(self._timeout_message(op, attempts))
        for header, _ in replies.values():
            if not header.ok:
                assert header.error is not None
                raise error_from_wire(header.error)
        return [decode_tree(replies[rid][0].result, replies[rid][1]) for rid, _ in messages]

    def _message(
        self, op: str, core: int | None, args: dict[str, Any], arrays: tuple[Any, ...]
    ) -> tuple[int, list[Any]]:
        """A fresh request id and the request's frames, refused here if over the server's limit."""
        rid = next(self._ids)
        header = {"v": PROTOCOL_VERSION, "id": rid, "op": op, "token": self._token, "core": core}
        frames = pack(header, arrays=arrays, args=args)
        size = sum(memoryview(f).nbytes for f in frames)
        if size > self.max_message_bytes:
            raise ProtocolError(
                f"a {op!r} message of {size} bytes exceeds the server's limit of "
                f"{self.max_message_bytes}; send smaller blocks "
                "(or raise `nmhw serve --max-message-mib`)"
            )
        return rid, frames

    def _exchange(
        self,
        messages: list[tuple[int, list[Any]]],
        replies: dict[int | None, tuple[Reply, list[Any]]],
        window: int,
    ) -> bool:
        """Send the messages not yet in ``replies``, at most ``window`` unanswered at a time, and
        collect their replies by id; False on a timeout, True when all are in or one is an error.

        A reply without an id (the server could not read the request) answers for all of them;
        one answered ``busy`` goes back to the end of the queue, the window shrunk to those still
        on their way (the server's own limit for this connection)."""
        sock = self._socket
        assert sock is not None
        todo = [m for m in messages if m[0] not in replies]
        by_id = dict(todo)
        waiting: set[int] = set()
        sent, total = 0, len(todo)
        full_ms = max(1, int(self.timeout_s * 1000))
        deadline = time.monotonic() + self.timeout_s
        # A blocking receive bounded by RCVTIMEO (timeout_s, set when the socket is made) costs
        # less per call than a poll before each receive; a stale or busy reply, which does not
        # extend the deadline, shortens it to what is left.
        shortened = False

        def wait_until_deadline(reserve_s: float = 0.0) -> bool:
            nonlocal shortened
            remaining = deadline - time.monotonic()
            if remaining <= reserve_s:
                return False
            sock.rcvtimeo, shortened = max(1, int(remaining * 1000)), True
            return True

        try:
            while waiting or sent < total:
                while sent < total and len(waiting) < window:
                    rid, frames = todo[sent]
                    try:
                        sock.send_multipart(frames, flags=zmq.NOBLOCK, copy=False)
                    except zmq.Again:
                        if waiting:  # read their replies meanwhile: each renews the deadline
                            break
                        if (
                            not self._await(sock, zmq.POLLOUT, deadline)
                            or time.monotonic() >= deadline
                        ):
                            return False
                        continue
                    waiting.add(rid)
                    sent += 1
                if self._monitor is not None and not self._await(sock, zmq.POLLIN, deadline):
                    return False
                try:
                    views = check_frames(sock.recv_multipart(copy=False), self.max_message_bytes)
                except zmq.Again:
                    return False
                reply = parse_header(Reply, views[0]) or validate(
                    Reply, read_header(views[0]), "reply header from the server"
                )
                if reply.id in waiting and reply.error is not None and reply.error.code == "busy":
                    waiting.discard(reply.id)
                    todo.append((reply.id, by_id[reply.id]))
                    total, window = total + 1, max(1, len(waiting))
                    reserve_s = 0.0  # with others on their way: resent after the next reply,
                    if not waiting:  # which renews the deadline; else now, leaving time for it
                        time.sleep(BUSY_PAUSE_S)
                        reserve_s = BUSY_RESEND_RESERVE * self.timeout_s
                    if not wait_until_deadline(reserve_s):
                        raise error_from_wire(reply.error)  # ServerBusyError: it was not run
                    continue
                if reply.id in waiting or reply.id is None:
                    replies[reply.id] = reply, decode_arrays(reply.arrays, views[1:])
                    if not reply.ok:
                        return True
                    waiting.discard(reply.id)
                    deadline = time.monotonic() + self.timeout_s
                    if shortened:
                        sock.rcvtimeo, shortened = full_ms, False
                    continue
                log.debug("stale_reply_dropped", url=self.url, id=reply.id)
                if not wait_until_deadline():
                    return False
            return True
        finally:
            if shortened:
                sock.rcvtimeo = full_ms

    def _timeout_message(self, op: str, attempts: int) -> str:
        hint = "check that `nmhw serve` runs there and is reachable"
        if self._server_public_key is not None:
            hint += ", and that server_public_key_file is the server's CURVE key"
        if op not in IDEMPOTENT_OPS:
            hint += (
                f"; {op!r} changes the core and was not resent: "
                "read the core to see whether it was applied"
            )
        return (
            f"no reply from {self.url} to {op!r} within {self.timeout_s:g} s "
            f"({attempts} attempt(s)); {hint}"
        )

    def close(self) -> None:
        with self._lock:
            self._close_monitor()
            if self._socket is not None:
                self._socket.close()
                self._socket = None
