"""Security and robustness of the server: refusals are clear errors, and the server keeps
serving."""

from __future__ import annotations

import json
import os
import socket
import threading
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest
import torch
import zmq
import zmq.auth

import nmhw
from backends.remote import connection as connection_module
from backends.remote.connection import Connection
from nmhw.errors import ConfigError, CoreInputError, StateError
from nmhw.remote import (
    AuthenticationError,
    CoreServer,
    HostedCores,
    ProtocolError,
    RemoteTimeoutError,
    ServerBusyError,
)
from nmhw.remote import server as server_module
from nmhw.remote.backlog import REQUESTS_AT_WORKERS
from nmhw.remote.hostile import cpu_seconds, wrong_token_handshakes
from nmhw.remote.hosting import BUSY
from nmhw.remote.keys import PLAIN_USERNAME
from nmhw.remote.protocol import PROTOCOL_VERSION, pack
from nmhw.remote.zap import ZAP_ENDPOINT, TokenAuthenticator

from .conftest import TOKEN, assert_still_serving, remote, thread_server

REPLY_WAIT_MS = 5000


def raw_request(
    url: str, frames: list, wait_ms: int = REPLY_WAIT_MS, password: str | None = TOKEN
) -> dict | None:
    """Send arbitrary frames from a fresh socket that authenticates at the handshake with
    ``password`` (None: not at all); the reply header, or None if none came (a refused
    handshake can drop the socket's only pipe before the send, which then waits for none)."""
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger, sock.sndtimeo = 0, wait_ms
    if password is not None:
        sock.plain_username, sock.plain_password = PLAIN_USERNAME, password.encode()
    sock.connect(url)
    try:
        try:
            sock.send_multipart(frames)
        except zmq.Again:
            return None
        if not sock.poll(wait_ms):
            return None
        return json.loads(sock.recv_multipart()[0])
    finally:
        sock.close()


@pytest.fixture
def router():
    """A bare ROUTER socket that lets in clients with TOKEN, as the server does (its own
    context, with a ZAP handler in a thread)."""
    ctx = zmq.Context()
    zap = ctx.socket(zmq.REP)
    zap.linger = 0
    zap.bind(ZAP_ENDPOINT)
    authenticator, stop = TokenAuthenticator(TOKEN, curve=False), threading.Event()

    def answer() -> None:
        while not stop.is_set():
            if zap.poll(50):
                authenticator.answer(zap)

    thread = threading.Thread(target=answer, daemon=True)
    thread.start()
    router = ctx.socket(zmq.ROUTER)
    router.linger = 0
    router.plain_server = True
    try:
        yield router
    finally:
        stop.set()
        thread.join(timeout=10)
        zap.close()
        router.close()
        ctx.term()


def request(op: str, *, token: str | None = TOKEN, arrays=(), **fields) -> list:
    header = {"v": PROTOCOL_VERSION, "id": 1, "op": op, "token": token, "core": 0}
    header.update({k: v for k, v in fields.items() if k != "args"})
    return [bytes(f) for f in pack(header, arrays=arrays, args=fields.get("args", {}))]


# ---------------------------------------------------------------------- authentication
@pytest.mark.parametrize("token", [None, "", "wrong", TOKEN + "x", TOKEN[:-1]])
def test_missing_or_wrong_token_is_refused(server, token):
    config = {} if token is None else {"token": token}
    start = time.monotonic()
    refused = (ConfigError, "0 bytes") if token == "" else (AuthenticationError, "bearer token")
    with pytest.raises(refused[0], match=refused[1]):  # an empty token is refused at home
        nmhw.create_core("remote", url=server.url, timeout_s=5.0, **config)
    assert time.monotonic() - start < 4.0  # refused at the handshake, not by a 5 s timeout
    # A peer with the token at the handshake but another one in its header is refused too.
    reply = raw_request(server.url, request("read", token=token))
    assert reply["ok"] is False and reply["error"]["code"] == "auth"
    assert "result" not in reply
    # Without the token at the handshake nothing is answered at all.
    assert raw_request(server.url, request("read"), 1000, password=token or None) is None
    assert_still_serving(server)


def test_a_token_refused_before_the_first_send_is_named_not_a_timeout(server):
    """Before: a handshake refused within a millisecond, before the client's first send, took
    the socket's pipe with it; the send found no room and the attempt was counted a timeout, so
    a wrong token read "no reply within 5 s" (in 1 to 2 of 5 runs of the test above; 4 of 6
    runs of 100 of these connections, given one attempt each, had one)."""
    for _ in range(300):
        connection = Connection(server.url, token="wrong", timeout_s=5.0, retries=0)
        try:
            with pytest.raises(AuthenticationError, match="refused the bearer token"):
                connection.call("hello")
        finally:
            connection.close()


def test_a_token_past_what_a_handshake_carries_is_refused_on_both_sides():
    """Before: a server with a 256-byte token started, and no client could ever connect
    (libzmq's ``Invalid argument``)."""
    long = "x" * 256
    with pytest.raises(ConfigError, match="has 256 bytes; a token has 1 to 255"):
        CoreServer(HostedCores([nmhw.create_core("ideal")]), token=long)
    with pytest.raises(ConfigError, match="has 256 bytes"):
        nmhw.create_core("remote", url="tcp://127.0.0.1:9", token=long)


def test_token_is_not_shown_by_the_client_config(server):
    core = remote(server)
    assert TOKEN not in repr(core.config) and TOKEN not in str(core.config.model_dump())
    core.close()


# ---------------------------------------------------------------------- malformed traffic
def test_garbage_bytes_on_the_tcp_port_do_not_harm_the_server(server):
    port = server.port
    for junk in (b"GET / HTTP/1.1\r\n\r\n", bytes(range(256)) * 4, b"\xff" + b"\0" * 8 + b"\x7f"):
        with socket.create_connection(("127.0.0.1", port), timeout=5) as s:
            s.sendall(junk)
    assert_still_serving(server)


@pytest.mark.parametrize(
    ("frames", "code"),
    [
        ([b"\x00\x01garbage"], "protocol"),
        ([b'{"v": 99, "id": 1, "op": "read"}'], "protocol"),
        ([json.dumps({"v": PROTOCOL_VERSION, "id": 1}).encode()], "auth"),
        (
            [
                json.dumps(
                    {
                        "v": PROTOCOL_VERSION,
                        "id": 1,
                        "op": "read",
                        "token": TOKEN,
                        "core": 0,
                        "args": {"rows": [0]},
                    }
                ).encode()
            ],
            "protocol",
        ),
        (
            [
                json.dumps(
                    {"v": PROTOCOL_VERSION, "id": 1, "op": "shutdown", "token": TOKEN}
                ).encode()
            ],
            "protocol",
        ),
        (
            [
                json.dumps(
                    {"v": PROTOCOL_VERSION, "id": 1, "op": "read", "token": TOKEN, "core": "0"}
                ).encode()
            ],
            "protocol",
        ),
    ],
    ids=["binary", "version", "no-token", "bad-args", "unknown-op", "str-core"],
)
def test_malformed_requests_get_protocol_errors(server, frames, code):
    reply = raw_request(server.url, frames)
    assert reply["ok"] is False and reply["error"]["code"] == code, reply
    assert_still_serving(server)


def test_a_refused_header_is_not_echoed_with_its_token(server):
    """Before: pydantic's message repeated the whole header, the token's tail included, in the
    reply (and the server's log: tests/test_logs.py)."""
    header = {"v": PROTOCOL_VERSION, "op": "status", "core": 0, "token": TOKEN}  # no "id"
    reply = raw_request(server.url, [json.dumps(header).encode()])
    assert (
        reply["error"]["code"] == "protocol" and "id: field required" in reply["error"]["message"]
    )
    assert TOKEN[-8:] not in reply["error"]["message"]
    assert_still_serving(server)


@pytest.mark.parametrize(
    ("op", "field", "value", "message"),
    [
        ("read", "args", '{"rows": [0, 1%s]}', "rows.1=100000"),
        ("program", "args", '{"row": 1%s}', "…: input should be less than or equal to"),
        ("read", "v", "1%s", "protocol version 1000000"),
        ("read", "core", "1%s", "core=100000"),  # before: echoed whole, 4,363 characters
        ("read", "arrays", '[{"dtype": "float32", "shape": [0, 2147483647, 2147483647]}]', "too"),
    ],
)
def test_huge_numbers_in_a_header_are_protocol_errors(server, op, field, value, message):
    """Before: a 4,000-digit row could not be put into check_region's message, and an empty
    array of 2**62 elements failed numpy's reshape: both an ``internal`` error and a traceback;
    a 4,000-digit version was echoed whole."""
    fields = {"v": str(PROTOCOL_VERSION), "id": "1", "op": f'"{op}"', "token": f'"{TOKEN}"'}
    fields |= {"core": "0", field: value.replace("%s", "0" * 4000)}
    header = "{" + ", ".join(f'"{k}": {v}' for k, v in fields.items()) + "}"
    arrays = [b""] if field == "arrays" else []
    reply = raw_request(server.url, [header.encode(), *arrays])
    assert reply["error"]["code"] == "protocol" and message in reply["error"]["message"], reply
    assert len(reply["error"]["message"]) < 400
    assert_still_serving(server)


def test_truncated_array_frame_is_refused(server):
    frames = request("matvec", arrays=(torch.zeros(4, 256),))
    frames[1] = frames[1][:-7]
    reply = raw_request(server.url, frames)
    assert reply["error"]["code"] == "protocol" and "truncated" in reply["error"]["message"]
    assert_still_serving(server)


def test_a_state_over_the_message_limit_names_the_limit_to_serve_with():
    """Before: the server sent it anyway and the client refused the reply: "exceeds the limit
    ...; send smaller blocks", though the client had sent nothing big."""
    with thread_server(cores=1, max_message_bytes=64 * 1024) as server:
        core = remote(server)
        with pytest.raises(ProtocolError, match=r"state is .* --max-message-mib 1 or more"):
            core.state_dict()
        assert_still_serving(server)


def test_oversized_messages_are_refused_and_the_server_keeps_serving():
    limit = 64 * 1024
    with thread_server(max_message_bytes=limit) as server:
        # One frame over libzmq's MAXMSGSIZE: the connection is dropped before Python sees it.
        assert (
            raw_request(server.url, request("matvec", arrays=(torch.zeros(100, 256),)), 1000)
            is None
        )
        # Frames each under the limit but together over it: an error reply.
        frames = request("matvec", arrays=(torch.zeros(40, 256), torch.zeros(40, 256)))
        reply = raw_request(server.url, frames)
        assert (
            reply["error"]["code"] == "protocol"
            and "exceeds the limit" in reply["error"]["message"]
        )
        core = remote(server)
        # The client splits a batch too large for one message and gets every row back.
        w = torch.rand(256, 256)
        with pytest.raises(ProtocolError, match="exceeds the server's limit"):
            core.program(w)
        for row in range(0, 256, 60):
            core.program(w[row : row + 60], row=row)
        x = torch.rand(300, 256)
        assert torch.allclose(core.matvec(x), x @ w, rtol=1e-5, atol=1e-5)
        xs = [
            torch.rand(130, 256),
            torch.rand(3, 256),
            torch.rand(200, 256),
        ]  # chunks in one stream
        for x, y in zip(xs, core.matvec_many(xs), strict=True):
            assert torch.allclose(y, x @ w, rtol=1e-5, atol=1e-5)
        core.close()
        assert_still_serving(server)


@pytest.mark.parametrize(
    ("op", "arrays", "args", "match"),
    [
        ("matvec", (torch.zeros(3, 10),), {}, "shape"),
        ("matvec", (torch.full((2, 256), float("nan")),), {}, "NaN"),
        ("matvec", (torch.zeros(2, 256, dtype=torch.float64),), {}, "float32"),
        ("matvec", (), {}, "one 2-D float32"),
        ("program", (torch.zeros(2, 3, 4),), {}, "2-D"),
        ("program", (torch.full((2, 2), float("inf")),), {}, "NaN or infinite"),
        ("program", (torch.zeros(4, 4),), {"row": 254}, "outside"),
        ("read", (), {"rows": [10, 5]}, "outside"),
        ("read", (), {"cols": [0, 10**6]}, "outside"),
        ("advance_time", (), {"seconds": -1.0}, "seconds"),
        ("set_output_gain", (torch.zeros(256),), {}, "positive"),
        ("set_output_gain", (torch.ones(3),), {"cols": [0, 4]}, "one per column"),
        ("set_output_gain", (torch.ones(2, 256),), {}, "one 1-D float32"),
        ("set_output_gain", (torch.full((256,), float("nan")),), {}, "NaN"),
        ("set_output_gain", (torch.full((256,), 1e-45),), {}, "from 1e-06 to 1e+06"),
        ("status", (torch.zeros(2),), {}, "status takes no arrays"),  # before: ignored
        ("drift_correct", (torch.zeros(2),), {}, "drift_correct takes no arrays"),
        ("read", (torch.zeros(2),), {}, "read takes no arrays"),
    ],
)
def test_invalid_tensors_and_ranges_get_input_errors(server, op, arrays, args, match):
    reply = raw_request(server.url, request(op, arrays=arrays, args=args))
    assert reply["ok"] is False and reply["error"]["code"] == "input", reply
    assert match in reply["error"]["message"]
    assert_still_serving(server)


def test_a_matvec_whose_reply_would_exceed_the_limit_is_refused_before_it_runs():
    """Before: a 200,000 × 1 batch onto all 256 columns (800 kB) made a 205 MB reply under a
    1 MiB limit."""
    with thread_server(cores=1, max_message_bytes=1 << 20) as server:
        x = torch.ones(200_000, 1)
        reply = raw_request(server.url, request("matvec", arrays=(x,), args={"rows": [0, 1]}))
        assert reply["error"]["code"] == "protocol", reply
        assert "send at most 1020 vectors per request" in reply["error"]["message"]
        assert server.hosted.cores[0].stats["mvms"] == 0  # refused before it was computed
        core = remote(server)  # the client splits such a batch itself, for its replies too
        w = torch.rand(1, 256)
        core.program(w)
        x = torch.rand(5000, 1)
        assert torch.equal(core.matvec(x, rows=(0, 1)), x @ w)
        core.close()


def _reply(sock: zmq.Socket) -> dict:
    assert sock.poll(REPLY_WAIT_MS), "no reply"
    return json.loads(sock.recv_multipart()[0])


def test_requests_past_a_connections_worker_backlog_are_answered_busy_and_not_run():
    """Before: the socket's thread queued every request it read for the workers (300 pipelined
    256 KiB programs on one connection left 263 waiting in the server's memory)."""
    n = 3 * REQUESTS_AT_WORKERS
    with thread_server(cores=1) as server:
        sock = zmq.Context.instance().socket(zmq.DEALER)
        sock.linger = 0
        sock.plain_username, sock.plain_password = PLAIN_USERNAME, TOKEN.encode()
        sock.connect(server.url)
        try:
            with server.hosted.locks[0]:  # the core is busy: every request is left to the workers
                for i in range(n):
                    sock.send_multipart(request("advance_time", id=i, args={"seconds": 1.0}))
                refused = [_reply(sock) for _ in range(n - REQUESTS_AT_WORKERS)]
            answered = [_reply(sock) for _ in range(REQUESTS_AT_WORKERS)]
        finally:
            sock.close()
        assert {r["error"]["code"] for r in refused} == {"busy"}
        assert "resend it once an earlier one is answered" in refused[0]["error"]["message"]
        assert all(r["ok"] for r in answered)
        assert sorted(r["id"] for r in refused + answered) == list(range(n))
        assert server.hosted.cores[0].time_s == REQUESTS_AT_WORKERS  # the refused were not run
        assert_still_serving(server)


def test_a_client_with_more_in_flight_than_the_backlog_resends_what_was_busy(monkeypatch):
    refusals, refused = [], threading.Event()

    def record(event, **kw):  # at the logger: the CLI tests' configure_logging stops caplog's
        refusals.append(kw)
        if kw.get("code") == "busy":
            refused.set()

    monkeypatch.setattr(server_module.log, "info", record)
    with thread_server(cores=1) as server:
        core = remote(server, requests_in_flight=4 * REQUESTS_AT_WORKERS)
        w = torch.rand(256, 256)
        core.program(w)
        xs = [torch.rand(2, 256) for _ in range(6 * REQUESTS_AT_WORKERS)]
        lock = server.hosted.locks[0]
        lock.acquire()  # busy until one is refused: the matvecs wait for a worker, to the backlog
        threading.Thread(target=lambda: (refused.wait(10), lock.release())).start()
        for x, y in zip(xs, core.matvec_many(xs), strict=True):
            assert torch.equal(y, x @ w)
        core.close()
    assert any(kw.get("code") == "busy" for kw in refusals)


def test_a_request_the_server_stays_busy_for_is_a_busy_error_saying_it_was_not_run(monkeypatch):
    """Before: a timeout telling the user to read the core to see whether it was applied,
    though the server had said it was not run; and, when a busy reply took a while, a timeout
    all the same: the last resend went out with less time left than its reply took."""
    monkeypatch.setattr(server_module.WorkerBacklog, "has_room", lambda self, peer: False)
    refuse = server_module.WorkerBacklog.defer

    def slow_refusal(self, room):
        time.sleep(0.07)
        return refuse(self, room)

    monkeypatch.setattr(server_module.WorkerBacklog, "defer", slow_refusal)
    monkeypatch.setattr(connection_module, "BUSY_RESEND_RESERVE", 0.9)  # 0.5 s of resends
    with thread_server(cores=1) as server:
        core = remote(server, timeout_s=5.0, retries=0)
        with pytest.raises(ServerBusyError, match="was not run"):
            core.program(torch.rand(8, 8))
        core.close()


def test_a_state_that_fails_its_checks_is_neither_loaded_nor_written(tmp_path):
    """Before: a seed of 2**64 was loaded and written to core-0.pt, and every matvec after it
    failed as an internal error, restarts included."""
    with thread_server("pcm", cores=1, state_dir=tmp_path) as server:
        core = remote(server)
        core.program(torch.full((8, 8), 0.5))
        saved, good = (tmp_path / "core-0.pt").read_bytes(), core.state_dict()
        infinite = torch.full_like(good["tensors"]["g_prog_uS"], float("inf"))
        for bad in (
            {**good, "seed": 2**64},
            {**good, "time_s": 10**400},
            {**good, "tensors": {**good["tensors"], "g_prog_uS": infinite}},
        ):
            with pytest.raises(StateError):
                core.load_state_dict(bad)
        assert (tmp_path / "core-0.pt").read_bytes() == saved
        assert bool(core.matvec(torch.rand(3, 256)).isfinite().all())
        core.close()


def test_an_error_message_that_is_not_utf8_still_gets_a_reply(server, monkeypatch):
    def fail(*args, **kwargs):
        raise CoreInputError("bad \ud800 value")

    monkeypatch.setattr(server.hosted, "execute", fail)
    header = json.loads(bytes(server.handle(request("read"))[0]))
    assert header["error"] == {"code": "input", "message": "bad \\ud800 value"}


def test_errors_reach_the_client_as_the_core_error_classes(server):
    core = remote(server)
    with pytest.raises(CoreInputError, match="finite"):
        core.advance_time(float("nan"))
    with pytest.raises(CoreInputError, match="does not exist"):
        core.connection.call("read", core=7)
    with pytest.raises(StateError):
        core.load_state_dict({"format": "nmhw.core/1", "backend": "quantized"})
    core.close()


def test_a_bad_state_is_refused_and_leaves_the_core_untouched(server):
    core = remote(server)
    w = torch.rand(16, 16)
    core.program(w)
    good = core.state_dict()
    for broken in (
        {**good, "generator": torch.zeros(3, dtype=torch.uint8)},
        {**good, "stats": {"mvms": "many"}},
        {**good, "time_s": float("inf")},
        {**good, "target": torch.zeros(5, 5)},
        {**good, "config": {"rows": 10}},
    ):
        with pytest.raises(StateError):
            core.load_state_dict(broken)
        after = core.state_dict()
        assert torch.equal(after["target"], good["target"]) and after["stats"] == good["stats"]
        assert torch.equal(after["generator"], good["generator"])
    core.close()


# ---------------------------------------------------------------------- configuration
def test_client_config_is_checked_against_the_server(server):
    with pytest.raises(ConfigError, match="core=2 does not exist"):
        remote(server, core=2)
    with pytest.raises(ConfigError, match="rows=100"):
        remote(server, rows=100)
    core = remote(server, rows=256, cols=256)
    assert core.shape == (256, 256)
    core.close()
    for url in ("localhost", "http://127.0.0.1:80", "127.0.0.1:0", "127.0.0.1:99999"):
        with pytest.raises(ConfigError, match="url"):
            nmhw.create_core("remote", url=url)


def test_listing_backends_does_not_connect():
    # Creating the class list must not need a server: the client connects only when created.
    assert nmhw.available_backends()["remote"].core_class.name == "remote"


# ---------------------------------------------------------------------- timeouts, retries, restarts
def test_no_server_means_a_bounded_timeout():
    with socket.socket() as s:  # a port nobody listens on
        s.bind(("127.0.0.1", 0))
        port = s.getsockname()[1]
    start = time.monotonic()
    with pytest.raises(RemoteTimeoutError, match="no reply"):
        nmhw.create_core("remote", url=f"127.0.0.1:{port}", token=TOKEN, timeout_s=0.3, retries=2)
    assert time.monotonic() - start < 5


def _seconds_until_no_reply(connection: Connection) -> float:
    """How long a ``status`` call takes to fail for want of a reply."""
    start = time.monotonic()
    with pytest.raises(RemoteTimeoutError, match="no reply"):
        connection.call("status", core=0)
    return time.monotonic() - start


def test_stale_replies_are_dropped_and_the_deadline_still_holds(router):
    """A reply to an earlier request is skipped; a peer that sends only such replies cannot keep
    the client waiting past its timeout."""
    port = router.bind_to_random_port("tcp://127.0.0.1")

    def reply(peer: bytes, rid: int, result: str) -> None:
        router.send_multipart(
            [peer, *pack({"v": PROTOCOL_VERSION, "id": rid, "ok": True}, result=result)]
        )

    stop = threading.Event()

    def serve() -> None:
        peer, header = router.recv_multipart()
        rid = json.loads(header)["id"]
        reply(peer, rid - 1, "stale")
        reply(peer, rid, "fresh")
        peer, header = router.recv_multipart()
        end = time.monotonic() + 6.0  # a client they kept waiting returns after ~7 s: > 4 s
        while time.monotonic() < end and not stop.wait(0.2):  # stale replies only
            reply(peer, json.loads(header)["id"] - 1, "stale")

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    connection = Connection(f"tcp://127.0.0.1:{port}", token=TOKEN, timeout_s=1.0, retries=0)
    try:
        assert connection.call("status", core=0) == "fresh"
        assert 0.9 < _seconds_until_no_reply(connection) < 4.0
    finally:
        stop.set()
        connection.close()
        thread.join(timeout=10)


def test_many_connections_made_and_closed_never_collide_on_a_monitor_address():
    """Before: each connection's handshake monitor was named after its socket's file descriptor,
    which a new socket reuses while libzmq still holds the closed one's monitor endpoint; CI
    failed on an "Address already in use" from a fresh client (70 of 400 here, made in a row)."""
    for _ in range(400):
        Connection("tcp://127.0.0.1:9", token=TOKEN, timeout_s=1.0, retries=0).close()


def test_a_late_busy_reply_does_not_extend_the_deadline(router, monkeypatch):
    """Before: after a ``busy`` near the deadline the resent request waited a whole timeout
    more (up to about twice ``timeout_s`` for one call)."""
    port = router.bind_to_random_port("tcp://127.0.0.1")
    monkeypatch.setattr(connection_module, "BUSY_RESEND_RESERVE", 0.0)  # resent however late

    def serve() -> None:
        peer, header = router.recv_multipart()
        time.sleep(1.4)
        busy = {"code": "busy", "message": "not run"}
        rid = json.loads(header)["id"]
        router.send_multipart(
            [peer, *pack({"v": PROTOCOL_VERSION, "id": rid, "ok": False, "error": busy})]
        )
        router.recv_multipart()  # the resent request, never answered

    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    connection = Connection(f"tcp://127.0.0.1:{port}", token=TOKEN, timeout_s=2.0, retries=0)
    try:
        assert 1.9 < _seconds_until_no_reply(connection) < 3.0  # before: 3.4
    finally:
        connection.close()
        thread.join(timeout=10)


def test_a_busy_reply_with_others_in_flight_is_resent_not_refused(router, monkeypatch):
    """With others of the call on their way, a request answered ``busy`` is resent (once the
    next reply renews the deadline), so ``BUSY_RESEND_RESERVE`` does not apply: set to the
    whole timeout, a client that applied it here would raise ``ServerBusyError`` at once."""
    port = router.bind_to_random_port("tcp://127.0.0.1")
    monkeypatch.setattr(connection_module, "BUSY_RESEND_RESERVE", 1.0)
    seen: list[int] = []

    def receive() -> dict | None:
        if not router.poll(5000):
            return None
        peer, header = router.recv_multipart()
        request = json.loads(header) | {"peer": peer}
        seen.append(request["args"]["n"])
        return request

    def answer(request: dict, **fields) -> None:
        header = {"v": PROTOCOL_VERSION, "id": request["id"], "ok": "error" not in fields}
        router.send_multipart([request["peer"], *pack(header | fields)])

    def serve() -> None:
        first, second, third = [receive() for _ in range(3)]  # the whole window on its way
        answer(first, error={"code": "busy", "message": "not run"})
        answer(second, result=1)  # the next reply: only then is the refused one resent
        resent = receive()
        answer(third, result=2)
        if resent is not None:
            answer(resent, result=0)

    assert _status_calls_answered_by(serve, port, 3, timeout_s=5.0, retries=0) == [0, 1, 2]
    assert seen == [0, 1, 2, 0]


def _status_calls_answered_by(
    serve: Callable[[], None], port: int, n: int, *, timeout_s: float, retries: int
) -> list[Any]:
    """``n`` status calls ``{"n": i}`` sent at once to a fake server ``serve`` runs on ``port``."""
    thread = threading.Thread(target=serve, daemon=True)
    thread.start()
    connection = Connection(
        f"tcp://127.0.0.1:{port}", token=TOKEN, timeout_s=timeout_s, retries=retries
    )
    try:
        return connection.call_many("status", [({"n": i}, ()) for i in range(n)], core=0, window=n)
    finally:
        connection.close()
        thread.join(timeout=10)


def test_client_reconnects_after_a_server_restart(tmp_path):
    w = torch.rand(256, 256)
    with thread_server(state_dir=tmp_path) as first:
        port = first.port
        core = remote(first, core=1, timeout_s=2.0, retries=5)
        core.program(w)
    # The server is gone; a new one on the same port and state directory takes its place.
    with thread_server(state_dir=tmp_path, port=port):
        assert torch.equal(core.read(), w)
        assert core.stats["cells_programmed"] == w.numel()
    core.close()


def test_non_idempotent_operations_are_not_resent(tmp_path):
    with thread_server() as server:
        core = remote(server, timeout_s=0.5, retries=3)
    with pytest.raises(RemoteTimeoutError, match="not resent"):
        core.program(torch.zeros(2, 2))
    core.close()


# ---------------------------------------------------------------------- concurrency
def test_concurrent_clients_get_their_own_results(server):
    """4 clients × 25 matvecs on 2 cores; each result must be its own x @ W (none lost or mixed)."""
    weights = [torch.rand(256, 256) for _ in range(2)]
    for i, w in enumerate(weights):
        c = remote(server, core=i)
        c.program(w)
        c.close()
    failures: list[str] = []

    def client(k: int) -> None:
        core = remote(server, core=k % 2)
        g = torch.Generator().manual_seed(k)
        try:
            for _ in range(25):
                x = torch.rand(8, 256, generator=g)
                if not torch.equal(core.matvec(x), x @ weights[k % 2]):
                    failures.append(f"client {k}: wrong result")
        except Exception as exc:  # noqa: BLE001 - reported below, with the client that saw it
            failures.append(f"client {k}: {exc!r}")
        finally:
            core.close()

    threads = [threading.Thread(target=client, args=(k,)) for k in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join(timeout=60)
    assert not any(t.is_alive() for t in threads)
    assert failures == []


class CountingSocket:
    """A client socket that records how many of its requests await a reply at once."""

    def __init__(self, sock: zmq.Socket) -> None:
        object.__setattr__(self, "_sock", sock)
        object.__setattr__(self, "outstanding", 0)
        object.__setattr__(self, "most_outstanding", 0)

    def send_multipart(self, *args, **kwargs):
        out = self._sock.send_multipart(*args, **kwargs)
        object.__setattr__(self, "outstanding", self.outstanding + 1)
        object.__setattr__(self, "most_outstanding", max(self.most_outstanding, self.outstanding))
        return out

    def recv_multipart(self, *args, **kwargs):
        frames = self._sock.recv_multipart(*args, **kwargs)
        object.__setattr__(self, "outstanding", self.outstanding - 1)
        return frames

    def __getattr__(self, name):
        return getattr(self._sock, name)

    def __setattr__(self, name, value):
        setattr(self._sock, name, value)


def test_matvec_many_keeps_several_requests_in_flight_and_returns_each_its_own_result(server):
    w = torch.rand(256, 256)
    core = remote(server, core=1, requests_in_flight=4)
    try:
        core.program(w)
        counting = CountingSocket(core.connection._socket)
        core.connection._socket = counting
        g = torch.Generator().manual_seed(3)
        xs = [torch.rand(n, 256, generator=g) for n in (1, 7, 100, 2, 50, 9, 30, 4, 8, 16)]
        ys = core.matvec_many(xs)
        assert counting.most_outstanding == 4 and counting.outstanding == 0
        assert all(torch.equal(y, x @ w) for x, y in zip(xs, ys, strict=True))
    finally:
        core.close()


def test_an_error_inside_matvec_many_raises_it_and_the_core_keeps_serving(server):
    w = torch.rand(256, 256)
    core = remote(server, core=1, requests_in_flight=8)
    try:
        core.program(w)
        xs = [torch.rand(4, 256) for _ in range(6)]
        xs[2] = torch.full((4, 256), float("nan"))
        with pytest.raises(CoreInputError, match="NaN"):
            core.matvec_many(xs)
        x = torch.rand(5, 256)  # the replies still on their way are dropped as stale
        assert torch.equal(core.matvec(x), x @ w)
        assert [
            torch.equal(y, x @ w) for x, y in zip(xs[3:], core.matvec_many(xs[3:]), strict=True)
        ] == [True] * 3
    finally:
        core.close()


def test_only_operations_that_change_nothing_may_overlap(server):
    connection = Connection(server.url, token=TOKEN, timeout_s=5.0, retries=0)
    try:
        with pytest.raises(ValueError, match="window=1"):
            connection.call_many("advance_time", [({"seconds": 1.0}, ())] * 2, core=0, window=2)
    finally:
        connection.close()


def test_after_a_timeout_only_the_unanswered_requests_are_resent(router):
    """A peer answers two of four pipelined requests, then goes quiet; the client's next socket
    sends only the other two."""
    port = router.bind_to_random_port("tcp://127.0.0.1")
    seen: list[list[int]] = [[], []]

    def serve() -> None:
        for attempt, count in ((0, 4), (1, 2)):
            got = []
            for _ in range(count):
                peer, header = router.recv_multipart()
                request = json.loads(header)
                got.append((request["args"]["n"], request["id"]))
            seen[attempt] = [n for n, _ in got]
            for n, rid in got[:2]:
                router.send_multipart(
                    [peer, *pack({"v": PROTOCOL_VERSION, "id": rid, "ok": True}, result=n)]
                )

    results = _status_calls_answered_by(serve, port, 4, timeout_s=2.0, retries=1)
    assert results == [0, 1, 2, 3]
    assert seen == [[0, 1, 2, 3], [2, 3]]


def test_a_slow_write_holds_up_only_its_own_core():
    """Writes run on workers: while one is slow, the other core answers and its own core waits."""
    with thread_server() as server:
        hosted_core = server.hosted.cores[0]
        program, writing, finish = hosted_core.program, threading.Event(), threading.Event()

        def slow_program(*args, **kwargs):
            writing.set()  # called under core 0's lock
            finish.wait(30)
            return program(*args, **kwargs)

        hosted_core.program = slow_program
        writer, reader0, reader1 = (remote(server, core=i, timeout_s=30.0) for i in (0, 0, 1))
        w, x = torch.rand(256, 256), torch.rand(4, 256)
        thread = threading.Thread(target=writer.program, args=(w,))
        thread.start()
        try:
            assert writing.wait(10)
            assert torch.equal(reader1.matvec(x), torch.zeros(4, 256))
            assert thread.is_alive()  # core 1 answered while core 0 was still being written
            read = []
            reading = threading.Thread(target=lambda: read.append(reader0.matvec(x)))
            reading.start()
            reading.join(0.3)
            assert reading.is_alive()  # core 0 waits for the write
            finish.set()
            reading.join(30)
            assert torch.equal(read[0], x @ w)
        finally:
            finish.set()
            thread.join(timeout=30)
            for c in (writer, reader0, reader1):
                c.close()


def test_writes_queued_for_a_held_core_leave_the_workers_to_other_cores():
    """Before: one queue for all workers; writes waiting for core 0's lock took both workers,
    and a write to idle core 1 waited behind them (the fuzzing's: 7 s, then a timeout)."""
    with thread_server(workers=2) as server:
        hosted_core = server.hosted.cores[0]
        program, writing, finish = hosted_core.program, threading.Event(), threading.Event()

        def slow_program(*args, **kwargs):
            writing.set()
            finish.wait(30)
            return program(*args, **kwargs)

        hosted_core.program = slow_program
        writers = [remote(server, core=0, timeout_s=30.0) for _ in range(3)]
        other = remote(server, core=1, timeout_s=30.0)
        w = torch.rand(256, 256)
        threads = [threading.Thread(target=c.program, args=(w,)) for c in writers]
        try:
            threads[0].start()
            assert writing.wait(10)
            for t in threads[1:]:
                t.start()
            time.sleep(0.5)  # the two other writes reach the server and queue for core 0
            done = threading.Thread(target=other.program, args=(w,))
            done.start()
            done.join(10)
            assert not done.is_alive() and all(t.is_alive() for t in threads)
            assert torch.equal(other.read(), w)
        finally:
            finish.set()
            for t in threads:
                t.join(timeout=30)
            for c in (*writers, other):
                c.close()
        assert torch.equal(server.hosted.cores[0].read(), w)  # all three writes ran


def test_execute_without_waiting_leaves_a_busy_core_alone():
    hosted = HostedCores([nmhw.create_core("ideal")])
    with hosted.locks[0]:
        assert hosted.execute("advance_time", 0, {"seconds": 1.0}, [], wait=False) is BUSY
    assert hosted.cores[0].time_s == 0.0
    assert hosted.execute("advance_time", 0, {"seconds": 1.0}, [], wait=False) == {"time_s": 1.0}


# ---------------------------------------------------------------------- CURVE encryption
def test_curve_encrypted_link(tmp_path):
    public, secret = zmq.auth.create_certificates(tmp_path, "server")
    with thread_server(curve_secret_key_file=secret) as server:
        core = remote(server, server_public_key_file=public)
        w = torch.rand(4, 4)
        core.program(w)
        assert torch.equal(core.read(rows=(0, 4), cols=(0, 4)), w)
        core.close()
        with pytest.raises(RemoteTimeoutError, match="CURVE"):  # a wrong key never gets through
            (tmp_path / "other").mkdir()
            other, _ = zmq.auth.create_certificates(tmp_path / "other", "server")
            remote(server, server_public_key_file=other, timeout_s=0.5, retries=0)
        with pytest.raises(RemoteTimeoutError):  # nor does a plain-text client
            remote(server, timeout_s=0.5, retries=0)
        with pytest.raises(AuthenticationError, match="at the handshake"):  # nor another token
            remote(server, server_public_key_file=public, token=TOKEN + "x", timeout_s=5.0)
    with (
        pytest.raises(ConfigError, match="only a public key"),
        thread_server(curve_secret_key_file=public),
    ):
        pass


@pytest.mark.parametrize("busy_poll_us", [0.0, 50.0])
def test_serves_whether_or_not_it_busy_polls(busy_poll_us):
    """The socket thread sleeps at once (0) or after a short busy poll; either way it answers
    requests that arrive while it sleeps, long after the last one."""
    w = torch.rand(256, 256)
    with thread_server(busy_poll_us=busy_poll_us) as server:
        core = remote(server)
        core.program(w)
        for _ in range(3):
            time.sleep(0.01)  # past the busy poll: the thread is asleep when the request comes
            assert torch.equal(core.matvec(w[:4]), w[:4] @ core.read())
        core.close()


@pytest.mark.skipif(not Path("/proc/self/task").is_dir(), reason="reads Linux's /proc")
def test_strangers_handshakes_do_not_start_the_busy_poll():
    """Before: every handshake, refused or not, set the socket thread spinning, so strangers
    with a wrong token kept a core busy (860 refusals a second: 77 % of one at the default 2 ms,
    44 % with no spin; benchmarks/bench_hostile_peers.py)."""
    with thread_server(busy_poll_us=1e6) as server:  # a second's spin after each message
        assert wrong_token_handshakes(server.url, 0.1) > 0
        before = cpu_seconds(os.getpid(), server._frontend.native_id)
        time.sleep(0.5)
        spent = cpu_seconds(os.getpid(), server._frontend.native_id) - before
        assert spent < 0.15  # spinning: ~0.5 s


def test_busy_poll_out_of_range_is_refused():
    with pytest.raises(ConfigError, match="busy_poll_us"):
        CoreServer(HostedCores([nmhw.create_core("ideal")]), token=TOKEN, busy_poll_us=-1)


@pytest.mark.parametrize("shape", [[0, 10**30], [0, 1 << 40], [2**31, 0]])
def test_a_huge_declared_shape_is_a_protocol_error(server, shape):
    """Before: an empty frame declared as [0, 10**30] failed inside numpy, as `internal`."""
    header = {
        "v": PROTOCOL_VERSION,
        "id": 1,
        "op": "matvec",
        "token": TOKEN,
        "core": 0,
        "args": {},
        "arrays": [{"dtype": "float32", "shape": shape}],
    }
    reply = raw_request(server.url, [json.dumps(header).encode(), b""])
    assert reply["error"]["code"] == "protocol", reply
    assert_still_serving(server)


def test_a_message_limit_that_carries_no_vector_is_refused():
    """Before: 1,024 bytes and up were accepted, and below 4 KiB plus a vector every matvec was
    refused ('send at most 0 vectors')."""
    hosted = HostedCores([nmhw.create_core("ideal", seed=0)])
    with pytest.raises(ConfigError, match=r"max_message_bytes >= 5120 \(one vector"):
        CoreServer(hosted, token=TOKEN, max_message_bytes=5119)
    CoreServer(hosted, token=TOKEN, max_message_bytes=5120)
