"""Hostile peers against a real `nmhw serve` process: what they can make it hold is bounded, and
legitimate clients keep being served. The probes are :mod:`nmhw.remote.hostile`; the same ones,
with the server's memory printed, are ``benchmarks/bench_hostile_peers.py``."""

from __future__ import annotations

import os
import socket
import time

import pytest
import zmq

from nmhw.remote import server as server_module
from nmhw.remote.hostile import (
    authenticated_silent_peer,
    flood_unfinished_message,
    idle_connections,
    more_frame,
    null_handshake,
    plain_handshake,
    rss_bytes,
    unread_replies,
)
from nmhw.remote.unread import UnreadReplies

from .conftest import TOKEN, ServeProcess, assert_still_serving, remote, thread_server

MB = 10**6
MAX_OPEN_FILES = 128


@pytest.fixture
def serve(token_file):
    servers = []

    def start(**options) -> ServeProcess:
        servers.append(
            ServeProcess(
                "--backend",
                "ideal",
                "--cores",
                "1",
                "--port",
                "0",
                token_file=token_file,
                **options,
            )
        )
        return servers[-1]

    yield start
    for s in servers:
        s.kill()


STRANGERS = pytest.mark.parametrize(
    "handshake", [null_handshake(), plain_handshake(b"wrong")], ids=["null", "plain-wrong-token"]
)


@STRANGERS
def test_a_stranger_is_disconnected_at_the_handshake(handshake):
    """Before: a NULL handshake was accepted, and the connection stayed open for its frames."""
    with thread_server(cores=1) as server:
        with (
            socket.create_connection(("127.0.0.1", server.port), timeout=5.0) as s,
            pytest.raises((ConnectionError, EOFError)),  # not a timeout: the server closes
        ):
            s.sendall(handshake + more_frame())  # (it may close while the frame is sent)
            while True:  # the server's greeting, then the end
                if not s.recv(65536):
                    raise EOFError
        assert_still_serving(server.url)


def test_replies_a_client_does_not_read_are_dropped_over_the_cap(monkeypatch):
    """Before: every reply was queued for a peer however much of them it left unread."""
    dropped = []  # recorded at the logger: the CLI tests' configure_logging stops caplog's records
    monkeypatch.setattr(server_module.log, "info", lambda event, **kw: dropped.append(event))
    with thread_server(cores=1, max_message_bytes=2 << 20) as server:
        hog = unread_replies(server.url, TOKEN, 12, 1024)  # 1 MiB replies, over a 2 MiB cap
        try:
            deadline = time.monotonic() + 20
            while server.hosted.cores[0].stats["mvms"] < 12 * 1024 and time.monotonic() < deadline:
                time.sleep(0.05)
            assert "reply_dropped_unread" in dropped
            assert_still_serving(server.url)
        finally:
            hog.close()


@pytest.mark.slow
@STRANGERS
def test_a_stranger_that_never_ends_a_message_is_not_buffered(serve, handshake):
    """Before: a NULL handshake, then 300 MiB of frames with MORE set, grew the server by 300 MB."""
    server = serve()
    before = rss_bytes(server.proc.pid)
    sent = flood_unfinished_message("127.0.0.1", server.port, handshake, 300 << 20, max_seconds=15)
    grown = rss_bytes(server.proc.pid) - before
    assert grown < 100 * MB, f"the server grew by {grown / MB:.0f} MB after {sent / MB:.0f} MB sent"
    assert_still_serving(server.url)


@pytest.mark.slow
def test_replies_a_client_does_not_read_are_capped(serve):
    """Before: 30 matvec replies of 16 MiB that the client never read grew the server by ~500 MB."""
    server = serve()
    before = rss_bytes(server.proc.pid)
    count, batch = 30, 16384  # 16 MiB each way
    hog = unread_replies(server.url, TOKEN, count, batch)
    try:
        probe = remote(server.url, timeout_s=30.0)
        deadline = time.monotonic() + 60
        while probe.stats["mvms"] < count * batch and time.monotonic() < deadline:
            time.sleep(0.2)
        assert probe.stats["mvms"] == count * batch
        probe.close()
        # the last reply is freed, and the heaps trimmed, a moment after its matvec is counted
        settle = time.monotonic() + 5
        while (grown := rss_bytes(server.proc.pid) - before) >= 100 * MB:
            if time.monotonic() > settle:
                break
            time.sleep(0.1)
        assert grown < 100 * MB, f"the server grew by {grown / MB:.0f} MB and stayed so for 5 s"
        assert_still_serving(server.url)
    finally:
        hog.close()


def _open_files(pid: int) -> int:
    return len(os.listdir(f"/proc/{pid}/fd"))


@pytest.mark.slow
def test_idle_connections_do_not_lock_out_a_client(serve):
    """Before: under `ulimit -n 128`, idle connections that had finished a NULL handshake held
    every descriptor for good, and silent ones for libzmq's 30 s handshake timeout."""
    server = serve(max_open_files=MAX_OPEN_FILES)
    spare = MAX_OPEN_FILES - _open_files(server.proc.pid)
    for handshake in (null_handshake(), b""):
        idle = idle_connections("127.0.0.1", server.port, spare + 5, handshake)
        try:
            time.sleep(0.5)
            start = time.monotonic()
            assert_still_serving(server.url, timeout_s=3.0, retries=3)
            assert time.monotonic() - start < 12.0
        finally:
            for s in idle:
                s.close()


def test_the_unread_reply_count_forgets_replies_written_and_peers_gone():
    tracker = zmq.MessageTracker()  # no frames to wait for: done
    unread = UnreadReplies(limit=100)
    unread.sent(b"gone", tracker, 90)
    assert unread.admit(b"other", 100) and not unread._pending


def test_an_authenticated_peer_that_stops_answering_is_dropped(monkeypatch):
    """Heartbeats: a connection that answers nothing is closed; a live client, idle as long,
    is still served."""
    monkeypatch.setattr(server_module, "HEARTBEAT_IVL_MS", 100)
    monkeypatch.setattr(server_module, "HEARTBEAT_TIMEOUT_MS", 500)
    with thread_server(cores=1) as server:
        live = remote(server.url)
        hung = authenticated_silent_peer("127.0.0.1", server.port, TOKEN)
        start = time.monotonic()
        with hung, pytest.raises((ConnectionError, EOFError)):
            while time.monotonic() - start < 10.0:
                if not hung.recv(4096):  # the server's PINGs, then the end
                    raise EOFError
        assert time.monotonic() - start < 5.0  # dropped after its 0.5 s heartbeat timeout
        assert live.describe().rows == 256 and live.time_s == 0.0
        live.close()
