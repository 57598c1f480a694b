"""The ZeroMQ server behind ``nmhw serve``.

Clients talk to a ROUTER socket owned by one thread, which checks each request in order: size
and frame limits, the JSON header and protocol version, the bearer token, the header's schema,
each array's bytes against its declared dtype and shape (a well-formed header is parsed and
validated in one pass, then its token checked; errors come in the order above). A request that
leaves its core unchanged (``matvec``, ``read``, ...) it then runs itself when the core's lock is
free, so the common round trip crosses no thread inside the server. A request that changes a
core (and writes its state to disk) or finds its core busy goes to a pool of worker threads; a
worker's reply comes back to the socket's thread over an in-process socket. Every operation runs
through :class:`~nmhw.remote.hosting.HostedCores`, under its core's lock. Whatever goes wrong
becomes an error reply; no request can stop the server.
Oversized frames never reach Python: libzmq's ``MAXMSGSIZE`` drops the sending connection.

What a peer can make the server hold is bounded (``docs/remote.md``, "Threat model and limits"):
a peer without the token is refused at the handshake (:mod:`nmhw.remote.zap`) and dropped if it
does not finish one within ``HANDSHAKE_TIMEOUT_MS``; a peer that stops answering heartbeats is
dropped; replies a peer does not read are capped per connection
(:class:`~nmhw.remote.unread.UnreadReplies`), and so are its requests waiting for the workers
(:class:`~nmhw.remote.backlog.WorkerBacklog`: past ``REQUESTS_AT_WORKERS``, ``busy``).
"""

from __future__ import annotations

import ipaddress
import itertools
import math
import os
import threading
import time
from typing import Any

import zmq
from typing_extensions import Self

from nmhw.errors import ConfigError
from nmhw.logs import get_logger
from nmhw.memory import trim_freed_memory
from nmhw.remote.backlog import WorkerBacklog
from nmhw.remote.dispatch import CoreQueues, Deferred
from nmhw.remote.errors import AuthenticationError, error_code
from nmhw.remote.hosting import BUSY, HostedCores
from nmhw.remote.keys import check_token, load_curve_keys, token_matches
from nmhw.remote.protocol import (
    COPY_BELOW_BYTES,
    DEFAULT_MAX_MESSAGE_BYTES,
    MUTATING_OPS,
    OP_ARGS,
    PROTOCOL_VERSION,
    Hello,
    Request,
    check_frames,
    decode_arrays,
    pack,
    parse_header,
    read_header,
    validate,
)
from nmhw.remote.unread import UnreadReplies
from nmhw.remote.zap import ZAP_DOMAIN, ZAP_ENDPOINT, TokenAuthenticator

log = get_logger(__name__)

_instances = itertools.count()


def is_loopback(host: str) -> bool:
    if host == "localhost":
        return True
    try:
        return ipaddress.ip_address(host).is_loopback
    except ValueError:
        return False


DEFAULT_BUSY_POLL_US = 2000.0
"""How long the socket thread keeps polling after a message before it sleeps. On a small VM
waking a sleeping thread is one of the dearest steps of a loopback round trip (``docs/remote.md``);
a client in a loop sends again well within 2 ms, and an idle server still sleeps."""


HANDSHAKE_TIMEOUT_MS = 5000
"""A connection that has not authenticated within this long is closed (libzmq's default is 30 s):
idle strangers must not hold the server's file descriptors."""
HEARTBEAT_IVL_MS, HEARTBEAT_TIMEOUT_MS = 10_000, 30_000
"""The server pings every connection this often and closes one that has not answered in time."""
REQUESTS_QUEUED = 8
"""Per connection, at most this many requests wait in libzmq for the socket's thread; then
libzmq stops reading that peer's connection (TCP pushes back; nothing is dropped). Those it has
read and left to the workers are bounded by ``backlog.REQUESTS_AT_WORKERS``."""
SMALL_REPLIES_QUEUED = 64
"""Per connection, at most this many replies wait in libzmq for a peer that does not read (more
are dropped); a client's own I/O thread reads replies as they come, so a live client never
reaches it. Replies smaller than ``COPY_BELOW_BYTES`` are bounded by this count alone."""


TRIM_AFTER_BYTES = 1 << 20
"""A message at least this large (a request or a reply) makes the next idle moment trim:
freed large blocks stay in glibc's heaps (it raises its mmap threshold as they are freed), so
after a burst of large messages the server would stay hundreds of MB larger for good
(:func:`~nmhw.memory.trim_freed_memory`)."""


class CoreServer:
    """Serve ``hosted`` cores at ``tcp://host:port`` (``port=0``: an ephemeral port)."""

    def __init__(
        self,
        hosted: HostedCores,
        *,
        token: str,
        host: str = "127.0.0.1",
        port: int = 0,
        workers: int = 4,
        max_message_bytes: int = DEFAULT_MAX_MESSAGE_BYTES,
        curve_secret_key_file: str | os.PathLike[str] | None = None,
        busy_poll_us: float = DEFAULT_BUSY_POLL_US,
    ) -> None:
        check_token(token)
        if workers < 1 or not 0 <= busy_poll_us <= 1e6:
            raise ConfigError("need workers >= 1, 0 <= busy_poll_us <= 1e6")
        hosted.limit_replies(int(max_message_bytes))  # replies obey the requests' limit
        self.busy_poll_s = busy_poll_us * 1e-6
        self.hosted = hosted
        self.host, self.port = host, int(port)
        self.workers = workers
        self.max_message_bytes = int(max_message_bytes)
        self.curve_keys = (
            None
            if curve_secret_key_file is None
            else load_curve_keys(curve_secret_key_file, secret=True)
        )
        self._token = token
        self._authenticator = TokenAuthenticator(token, curve=self.curve_keys is not None)
        self._unread = UnreadReplies(self.max_message_bytes)
        self._backlog = WorkerBacklog()
        self._large_since_trim = False
        self._context: zmq.Context | None = None
        self._frontend: threading.Thread | None = None
        self._threads: list[threading.Thread] = []
        self._jobs = CoreQueues()
        self._stopping = threading.Event()
        self._stopped = threading.Event()
        self.url: str | None = None

    # ------------------------------------------------------------------ lifecycle
    def start(self) -> str:
        """Bind and start serving in background threads; returns the URL clients connect to."""
        if self._context is not None:
            raise RuntimeError("server already started")
        ctx = self._context = zmq.Context()
        name = f"inproc://nmhw-serve-{os.getpid()}-{next(_instances)}"
        zap = ctx.socket(zmq.REP)  # bound before the frontend: libzmq asks it about every peer
        zap.linger = 0
        zap.bind(ZAP_ENDPOINT)
        frontend = ctx.socket(zmq.ROUTER)
        frontend.linger = 0
        frontend.setsockopt(zmq.MAXMSGSIZE, self.max_message_bytes)
        frontend.handshake_ivl = HANDSHAKE_TIMEOUT_MS
        frontend.heartbeat_ivl, frontend.heartbeat_timeout = HEARTBEAT_IVL_MS, HEARTBEAT_TIMEOUT_MS
        frontend.heartbeat_ttl = HEARTBEAT_TIMEOUT_MS
        frontend.sndhwm, frontend.rcvhwm = SMALL_REPLIES_QUEUED, REQUESTS_QUEUED
        frontend.zap_domain = ZAP_DOMAIN.encode()
        if ":" in self.host:
            frontend.ipv6 = True
        if self.curve_keys is not None:
            frontend.curve_publickey, frontend.curve_secretkey = self.curve_keys
            frontend.curve_server = True
        else:
            frontend.plain_server = True
        host = f"[{self.host}]" if ":" in self.host else self.host
        try:
            if self.port == 0:
                self.port = frontend.bind_to_random_port(f"tcp://{host}")
            else:
                frontend.bind(f"tcp://{host}:{self.port}")
        except zmq.ZMQError as exc:
            frontend.close()
            zap.close()
            ctx.term()
            self._context = None
            raise ConfigError(f"cannot listen on {host}:{self.port}: {exc}") from None
        frontend.copy_threshold = COPY_BELOW_BYTES
        self.url = f"tcp://{host}:{self.port}"
        if not is_loopback(self.host):
            log.warning(
                "listening_beyond_loopback", url=self.url, curve=self.curve_keys is not None
            )
        replies = ctx.socket(zmq.PULL)
        replies.linger = 0
        replies.bind(f"{name}-replies")
        control = ctx.socket(zmq.PAIR)
        control.bind(f"{name}-control")
        self._control = ctx.socket(zmq.PAIR)
        self._control.connect(f"{name}-control")
        self._frontend = threading.Thread(
            target=self._serve, args=(frontend, replies, control, zap), daemon=True
        )
        self._threads = [
            threading.Thread(target=self._work, args=(f"{name}-replies",), daemon=True)
            for _ in range(self.workers)
        ]
        for t in (self._frontend, *self._threads):
            t.start()
        log.info("serving", url=self.url, cores=len(self.hosted.cores), workers=self.workers)
        return self.url

    def stop(self) -> None:
        """Stop serving (idempotent): operations in progress finish first, queued ones are
        dropped."""
        if self._context is None or self._stopping.is_set():
            return
        self._stopping.set()
        self._jobs.close()
        for t in self._threads:  # the socket's thread still forwards their last replies
            t.join()
        self._control.send(b"TERMINATE")
        assert self._frontend is not None
        self._frontend.join()
        self._control.close()
        self._context.term()
        self._stopped.set()

    def wait(self, timeout: float | None = None) -> bool:
        """Block until :meth:`stop` completes (or ``timeout`` seconds); True if stopped."""
        return self._stopped.wait(timeout)

    def __enter__(self) -> Self:
        self.start()
        return self

    def __exit__(self, *exc: object) -> None:
        self.stop()

    # ------------------------------------------------------------------ threads
    def _serve(
        self, frontend: zmq.Socket, replies: zmq.Socket, control: zmq.Socket, zap: zmq.Socket
    ) -> None:
        """The socket's thread: answers what it can at once, queues the rest for the workers,
        and answers libzmq's questions about connecting peers (ZAP).
        For ``busy_poll_s`` after each client's message it polls without sleeping: a client that
        sends its next request within that time does not wait for this thread to be woken."""
        poller = zmq.Poller()
        for sock in (frontend, replies, control, zap):
            poller.register(sock, zmq.POLLIN)
        last = -math.inf
        try:
            while True:
                spinning = time.perf_counter() - last < self.busy_poll_s
                if not spinning and self._large_since_trim:
                    trim_freed_memory()  # idle: give back what large messages left in the heaps
                    self._large_since_trim = False
                ready = dict(poller.poll(0 if spinning else None))
                if not ready:
                    continue
                if control in ready:
                    return
                if zap in ready:
                    self._authenticator.answer(zap)
                    if len(ready) == 1:
                        continue  # a handshake is not a client's traffic: no spin for it
                if replies in ready:
                    frames = replies.recv_multipart(copy=False)
                    self._backlog.done(bytes(frames[0]))
                    self._reply(frontend, frames)
                if frontend in ready:
                    self._request(frontend)
                last = time.perf_counter()
        finally:
            for sock in (frontend, replies, control, zap):
                sock.close()

    def _request(self, frontend: zmq.Socket) -> None:
        """Answer one request, or queue it for a worker (its frames are freed on return)."""
        frames = frontend.recv_multipart(copy=False)
        if len(frames) > 1 and memoryview(frames[-1]).nbytes >= TRIM_AFTER_BYTES:
            self._large_since_trim = True
        peer = bytes(frames[0])
        reply = self.handle(frames[1:], wait=False, room=self._backlog.has_room(peer))
        if isinstance(reply, Deferred):
            self._backlog.add(peer)
            self._jobs.put(reply.core, frames)
        else:
            self._reply(frontend, [frames[0], *reply])

    def _reply(self, frontend: zmq.Socket, frames: list[Any]) -> None:
        """Send a reply (the peer's routing id, then its frames); a large one is tracked until
        libzmq has written it, and dropped if the peer has not taken ``max_message_bytes`` of
        earlier replies yet (it is not reading; a client that is resends after its timeout)."""
        size = 0
        for f in frames[1:]:
            size += memoryview(f).nbytes
        if size < COPY_BELOW_BYTES:
            frontend.send_multipart(frames, copy=False)
            return
        self._large_since_trim = self._large_since_trim or size >= TRIM_AFTER_BYTES
        peer = bytes(frames[0])
        if not self._unread.admit(peer, size):
            log.info("reply_dropped_unread", bytes=size, limit=self._unread.limit)
            return
        tracked = [
            zmq.Frame(f.buffer if isinstance(f, zmq.Frame) else f, track=True) for f in frames[1:]
        ]
        frontend.send_multipart([frames[0], *tracked], copy=False)
        self._unread.sent(peer, zmq.MessageTracker(*tracked), size)

    def _work(self, address: str) -> None:
        """A worker: runs queued requests, which may wait for their core or write to disk."""
        assert self._context is not None
        sock = self._context.socket(zmq.PUSH)
        sock.linger = 0
        sock.copy_threshold = COPY_BELOW_BYTES
        sock.connect(address)
        try:
            while (job := self._jobs.take()) is not None:
                core, frames = job
                try:
                    if not self._stopping.is_set():
                        sock.send_multipart([frames[0], *self.handle(frames[1:])], copy=False)
                finally:
                    self._jobs.done(core)
        finally:
            sock.close()

    # ------------------------------------------------------------------ one request
    def handle(
        self, frames: list[Any], *, wait: bool = True, room: bool = True
    ) -> list[Any] | Deferred:
        """The reply frames for one request's frames; never raises.

        ``wait=False`` (the socket's thread) answers :class:`Deferred` (the request's core)
        instead of running an operation that changes a core or would wait for the core's lock:
        those go to a worker, which calls this again with ``wait=True``; or, without ``room``
        for the peer's, ``busy``."""
        rid = None
        op = None
        try:
            views = check_frames(frames, self.max_message_bytes)
            # A well-formed header is parsed and validated in one pass; any other is taken apart
            # step by step, its token checked before its schema: a stranger learns nothing more.
            request = parse_header(Request, views[0])
            if request is None:
                header = read_header(views[0])
                rid = header.get("id") if type(header.get("id")) is int else None
                token = header.get("token")
            else:
                rid, token = request.id, request.token
            if not token_matches(token, self._token):
                raise AuthenticationError(
                    "missing or wrong bearer token; pass the token the server was started with"
                )
            if request is None:
                request = validate(Request, header, "request header")
            op = request.op
            tensors = decode_arrays(request.arrays, views[1:])
            if op == "hello":
                seed = validate(OP_ARGS[op], request.args, "hello arguments").seed
                if seed is not None:  # a session on a fresh core: a worker may wait for its lock
                    if not wait:
                        return self._defer(request, room)
                    self.hosted.start_session(request.core, seed)
                result = self.hello()
            elif not wait and op in MUTATING_OPS:
                return self._defer(request, room)
            else:
                result = self.hosted.execute(op, request.core, request.args, tensors, wait=wait)
                if result is BUSY:
                    return self._defer(request, room)
            return pack({"v": PROTOCOL_VERSION, "id": rid, "ok": True}, result=result)
        except Exception as exc:  # every failure becomes a reply; the server keeps serving
            code = error_code(exc)
            if code == "internal":
                log.exception("request_failed", op=op)
                message = (
                    f"internal server error ({type(exc).__name__}); the server's log has details"
                )
            else:
                (log.warning if code == "auth" else log.info)(
                    "request_refused", op=op, code=code, reason=str(exc)[:200]
                )
                # Headers are UTF-8: a lone surrogate in a message must not stop the reply.
                message = str(exc).encode("utf-8", "backslashreplace").decode()
            error = {"code": code, "message": message}
            return pack({"v": PROTOCOL_VERSION, "id": rid, "ok": False, "error": error})

    def _defer(self, request: Request, room: bool) -> Deferred:
        """For a worker if the peer has ``room``, else ``busy``. A core index that is missing
        or out of range queues too: the worker answers with the error."""
        self._backlog.defer(room)
        return Deferred(request.core)

    def hello(self) -> dict[str, Any]:
        return Hello(
            protocol=PROTOCOL_VERSION,
            cores=len(self.hosted.cores),
            descriptions=self.hosted.describe(),
            max_message_bytes=self.max_message_bytes,
            persistent=self.hosted.state_dir is not None,
        ).model_dump(mode="json")
