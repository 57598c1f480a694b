"""Servers for the remote tests: in a thread (fast) or as an `nmhw serve` subprocess (real kills).

Only loopback addresses, ephemeral ports, and every wait bounded in time.
"""

from __future__ import annotations

import contextlib
import os
import queue
import re
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Iterator
from pathlib import Path

import pytest
import torch

import nmhw
from nmhw.remote import CoreServer, HostedCores

TOKEN = "test-token-0123456789"
URL_LINE = re.compile(r"at (tcp://127\.0\.0\.1:\d+)")
START_TIMEOUT_S = 60.0


@contextlib.contextmanager
def thread_server(
    backend: str = "ideal",
    cores: int = 2,
    *,
    state_dir: Path | None = None,
    port: int = 0,
    same_seed: bool = False,
    seeds: list[int] | None = None,
    **options,
) -> Iterator[CoreServer]:
    seeds = seeds or [0 if same_seed else i for i in range(cores)]
    hosted = HostedCores([nmhw.create_core(backend, seed=s) for s in seeds], state_dir=state_dir)
    hosted.restore()
    server = CoreServer(hosted, token=TOKEN, host="127.0.0.1", port=port, **options)
    server.start()
    try:
        yield server
    finally:
        server.stop()


@pytest.fixture(scope="module")
def server() -> Iterator[CoreServer]:
    """One server per test module; tests that need a fresh one use :func:`thread_server`."""
    with thread_server() as s:
        yield s


def remote(server_or_url, core: int = 0, **config) -> nmhw.MVMCore:
    url = server_or_url if isinstance(server_or_url, str) else server_or_url.url
    config = {"token": TOKEN, "timeout_s": 5.0, **config}
    return nmhw.create_core("remote", url=url, core=core, **config)


def assert_still_serving(server_or_url, core: int = 0, **config) -> None:
    """A fresh client programs a block and reads it back."""
    c = remote(server_or_url, core=core, **config)
    try:
        w = torch.rand(8, 8)
        c.program(w)
        assert torch.equal(c.read(rows=(0, 8), cols=(0, 8)), w)
    finally:
        c.close()


class ServeProcess:
    """`nmhw serve` in a subprocess; ``url`` once it printed it."""

    def __init__(self, *args: str, token_file: Path, max_open_files: int | None = None) -> None:
        limit = (
            ""
            if max_open_files is None
            # as `ulimit -n` would
            else (
                "import resource; "
                f"resource.setrlimit(resource.RLIMIT_NOFILE, ({max_open_files},) * 2); "
            )
        )
        code = f"{limit}import sys; from nmhw.cli import main; sys.exit(main())"
        cmd = [
            sys.executable,
            "-c",
            code,
            "serve",
            "--host",
            "127.0.0.1",
            "--token-file",
            str(token_file),
            *args,
        ]
        env = {**os.environ, "OMP_NUM_THREADS": "1"}
        self.proc = subprocess.Popen(
            cmd, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, env=env
        )
        self.lines: list[str] = []
        lines: queue.Queue[str] = queue.Queue()
        threading.Thread(
            target=lambda: [lines.put(x) for x in self.proc.stdout], daemon=True
        ).start()
        deadline = time.monotonic() + START_TIMEOUT_S
        while (remaining := deadline - time.monotonic()) > 0 and self.proc.poll() is None:
            try:
                line = lines.get(timeout=min(remaining, 0.5))
            except queue.Empty:
                continue
            self.lines.append(line)
            if m := URL_LINE.search(line):
                self.url = m.group(1)
                self.port = int(self.url.rsplit(":", 1)[1])
                return
        self.kill()
        pytest.fail(f"nmhw serve did not start: {''.join(self.lines)}")

    def kill(self, sig: int = signal.SIGKILL) -> None:
        if self.proc.poll() is None:
            self.proc.send_signal(sig)
        self.proc.wait(timeout=30)


@pytest.fixture
def token_file(tmp_path) -> Path:
    path = tmp_path / "token"
    path.write_text(TOKEN + "\n")
    return path
