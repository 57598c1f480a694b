"""The floors a remote round trip is measured against: a bare ZeroMQ echo, raw bytes over a
Unix-domain socket, and both ends' code in one process (``benchmarks/bench_remote.py``)."""

from __future__ import annotations

import subprocess
import sys
from multiprocessing.connection import Client
from pathlib import Path

import torch
import zmq

from nmhw.remote import CoreServer
from nmhw.remote.protocol import PROTOCOL_VERSION, pack

ECHO_SERVER = """
import sys
import numpy as np, torch, zmq
torch.set_num_threads(1)
sock = zmq.Context().socket(zmq.ROUTER)
print(sock.bind_to_random_port("tcp://127.0.0.1"), flush=True)
w = torch.rand(256, 256)
while True:
    frames = sock.recv_multipart(copy=False)
    if sys.argv[1] == "matvec":  # the header goes back as it came, the batch times w
        frames[2] = (
            torch.from_numpy(np.frombuffer(frames[2], np.float32).reshape(-1, 256)) @ w
        ).numpy()
    sock.send_multipart(frames, copy=False)
"""


class Echo:
    """A bare ZeroMQ round trip of a matvec request's frames, sent back as they came (the reply
    of a matvec has the same size): the transport's share of a remote call, with no code at
    either end. With ``matvec=True`` the far end also multiplies the batch by a weight matrix,
    with nothing else: the floor for any server that computes the product in another process."""

    def __init__(self, matvec: bool = False) -> None:
        mode = "matvec" if matvec else "echo"
        self.proc = subprocess.Popen(
            [sys.executable, "-c", ECHO_SERVER, mode], stdout=subprocess.PIPE, text=True
        )
        self.sock = zmq.Context.instance().socket(zmq.DEALER)
        self.sock.linger = 0
        self.sock.connect(f"tcp://127.0.0.1:{int(self.proc.stdout.readline())}")

    def matvec(self, x: torch.Tensor) -> None:
        header = {"v": PROTOCOL_VERSION, "id": 0, "op": "matvec", "token": "x" * 43, "core": 0}
        self.sock.send_multipart(pack(header, arrays=(x,), args={"rows": None, "cols": None}))
        self.sock.recv_multipart(copy=False)

    def close(self) -> None:
        self.sock.close()
        self.proc.kill()
        self.proc.wait()


UNIX_SERVER = """
import sys
import numpy as np, torch
from multiprocessing.connection import Listener
torch.set_num_threads(1)
listener = Listener(sys.argv[2], family="AF_UNIX")
print("listening", flush=True)
conn, w, buffer = listener.accept(), torch.rand(256, 256), bytearray(4 << 20)
while True:
    try:
        n = conn.recv_bytes_into(buffer)  # raw bytes only: these calls never unpickle
    except EOFError:
        break
    data = memoryview(buffer)[:n]
    if sys.argv[1] == "matvec":
        data = (
            torch.from_numpy(np.frombuffer(buffer, np.float32, n // 4).reshape(-1, 256)) @ w
        ).numpy()
    conn.send_bytes(data)
"""


class UnixFloor:
    """The cheapest same-host round trip: the batch's raw bytes over a Unix-domain socket
    (``multiprocessing.connection``, no ZeroMQ, no I/O threads, no header), sent back as they
    came or, with ``matvec=True``, multiplied by a weight matrix — the floor for any transport
    whose caller waits while another process computes."""

    def __init__(self, folder: Path, matvec: bool = False) -> None:
        mode = "matvec" if matvec else "echo"
        path = str(folder / f"floor-{mode}.sock")
        self.proc = subprocess.Popen(
            [sys.executable, "-c", UNIX_SERVER, mode, path], stdout=subprocess.PIPE, text=True
        )
        self.proc.stdout.readline()
        self.conn = Client(path, family="AF_UNIX")
        self.buffer = bytearray(4 << 20)

    def matvec(self, x: torch.Tensor) -> None:
        self.conn.send_bytes(x.numpy())
        self.conn.recv_bytes_into(self.buffer)

    def close(self) -> None:
        self.conn.close()
        self.proc.wait()


class InProcessSocket:
    """Stands in for a client's socket: hands the frames straight to a server's ``handle``, so
    the time measured is the CPU work of both ends (validation, encoding, the core) without
    the network and without the thread and process switches of a real round trip."""

    def __init__(self, server: CoreServer) -> None:
        self.server, self.reply = server, None

    def send_multipart(self, frames, **_):
        self.reply = self.server.handle(frames)

    def recv_multipart(self, **_):
        return self.reply

    def close(self):
        pass
