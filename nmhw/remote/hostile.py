"""Hostile peers: the probes the server's limits are tested and measured with.

Each speaks just enough ZMTP 3.0 over a plain TCP socket (RFC 23) to do what a well-behaved
libzmq peer never would — finish a NULL handshake and then never end a message, hold
connections open doing nothing — or uses a real DEALER that never reads its replies, or
knocks again and again with a wrong token. They are
bounded in bytes and time, and meant for loopback tests of one's own server only
(``tests/remote/test_hostile_peers.py``, ``benchmarks/bench_hostile_peers.py``).
"""

from __future__ import annotations

import os
import socket
import struct
import time
from pathlib import Path

import torch
import zmq

from nmhw.remote.keys import PLAIN_USERNAME
from nmhw.remote.protocol import PROTOCOL_VERSION, pack
from nmhw.remote.zap import handshake_monitor

FRAME_BYTES = 1 << 20
"""Each frame of the unfinished message: well under any ``MAXMSGSIZE``."""


def greeting(mechanism: bytes) -> bytes:
    """A ZMTP 3.0 greeting of a client that speaks ``mechanism``."""
    return b"\xff" + b"\0" * 8 + b"\x7f" + b"\x03\x00" + mechanism.ljust(20, b"\0") + b"\0" * 32


def command(name: bytes, body: bytes) -> bytes:
    data = bytes([len(name)]) + name + body
    if len(data) < 256:
        return b"\x04" + bytes([len(data)]) + data
    return b"\x06" + struct.pack(">Q", len(data)) + data


def null_handshake() -> bytes:
    """What a DEALER sends to finish a NULL handshake: its greeting and READY."""
    prop = bytes([11]) + b"Socket-Type" + struct.pack(">I", 6) + b"DEALER"
    return greeting(b"NULL") + command(b"READY", prop)


def plain_handshake(password: bytes) -> bytes:
    """A PLAIN greeting and HELLO with ``password`` (sent without waiting for the server)."""
    body = bytes([len(PLAIN_USERNAME)]) + PLAIN_USERNAME + bytes([len(password)]) + password
    return greeting(b"PLAIN") + command(b"HELLO", body)


def authenticated_silent_peer(host: str, port: int, token: str) -> socket.socket:
    """A raw connection that finishes a PLAIN handshake with the token and then neither sends
    nor answers anything (libzmq's heartbeats included), like a client that hung."""
    s = socket.create_connection((host, port), timeout=5.0)
    s.sendall(plain_handshake(token.encode()))
    _read_command(s, b"WELCOME", skip=64)  # after the server's greeting
    prop = bytes([11]) + b"Socket-Type" + struct.pack(">I", 6) + b"DEALER"
    s.sendall(command(b"INITIATE", prop))
    _read_command(s, b"READY")
    return s


def _read_command(s: socket.socket, name: bytes, skip: int = 0) -> None:
    data = b""
    while bytes([len(name)]) + name not in data[skip:]:
        chunk = s.recv(4096)
        if not chunk:
            raise ConnectionError(f"closed before {name.decode()}")
        data += chunk


def more_frame(size: int = FRAME_BYTES) -> bytes:
    """One message frame with MORE set (the message never ends)."""
    return b"\x03" + struct.pack(">Q", size) + b"\0" * size


def flood_unfinished_message(
    host: str, port: int, handshake: bytes, total_bytes: int, max_seconds: float
) -> int:
    """Send ``handshake``, then frames with MORE set and never a last one, reconnecting whenever
    the server closes the connection, until ``total_bytes`` are accepted by the kernel or
    ``max_seconds`` pass; returns the bytes sent after handshakes."""
    frame, sent = more_frame(), 0
    deadline = time.monotonic() + max_seconds
    while sent < total_bytes and time.monotonic() < deadline:
        try:
            with socket.create_connection((host, port), timeout=2.0) as s:
                s.sendall(handshake)
                while sent < total_bytes and time.monotonic() < deadline:
                    s.sendall(frame)
                    sent += len(frame)
        except OSError:  # refused, reset or timed out: try again on a new connection
            time.sleep(0.01)
    return sent


def idle_connections(
    host: str, port: int, count: int, handshake: bytes = b""
) -> list[socket.socket]:
    """``count`` connections that send ``handshake`` (nothing by default) and then sit idle."""
    out = []
    for _ in range(count):
        s = socket.create_connection((host, port), timeout=2.0)
        if handshake:
            s.sendall(handshake)
        out.append(s)
    return out


def unread_replies(url: str, token: str, count: int, batch: int, cols: int = 256) -> zmq.Socket:
    """A DEALER with the token that sends ``count`` matvecs of ``batch`` × ``cols`` and never
    reads a reply; it takes in as little as libzmq allows. Close the socket to end it."""
    sock = zmq.Context.instance().socket(zmq.DEALER)
    sock.linger = 0
    sock.rcvhwm, sock.rcvbuf = 1, 4096
    sock.plain_username, sock.plain_password = PLAIN_USERNAME, token.encode()
    sock.connect(url)
    x = torch.zeros(batch, cols)
    for i in range(count):
        header = {"v": PROTOCOL_VERSION, "id": i, "op": "matvec", "token": token, "core": 0}
        sock.send_multipart(pack(header, arrays=(x,), args={}), copy=False)
    return sock


def wrong_token_handshakes(url: str, seconds: float, refusal_wait_s: float = 1.0) -> int:
    """Open a DEALER with a wrong token, wait (up to ``refusal_wait_s``) for its refusal, close
    it, and again, for ``seconds``; the number of handshakes refused."""
    context, refused = zmq.Context.instance(), 0
    end = time.monotonic() + seconds
    while time.monotonic() < end:
        sock = context.socket(zmq.DEALER)
        sock.linger = 0
        sock.plain_username, sock.plain_password = PLAIN_USERNAME, b"wrong"
        monitor = handshake_monitor(sock, zmq.EVENT_HANDSHAKE_FAILED_AUTH)
        sock.connect(url)
        refused += bool(monitor.poll(int(refusal_wait_s * 1000)))
        sock.disable_monitor()
        monitor.close()
        sock.close()
    return refused


def cpu_seconds(pid: int, thread_id: int | None = None) -> float:
    """The CPU time, user and system, that process ``pid`` (or its thread ``thread_id``, a
    native id) has used so far (Linux)."""
    task = f"/proc/{pid}" if thread_id is None else f"/proc/{pid}/task/{thread_id}"
    fields = Path(f"{task}/stat").read_text().rsplit(")", 1)[1].split()
    return (int(fields[11]) + int(fields[12])) / os.sysconf("SC_CLK_TCK")


def rss_bytes(pid: int) -> int:
    """The resident set size of process ``pid`` (Linux)."""
    for line in Path(f"/proc/{pid}/status").read_text().splitlines():
        if line.startswith("VmRSS:"):
            return int(line.split()[1]) * 1024
    raise OSError(f"no VmRSS for process {pid}")
