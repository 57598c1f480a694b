"""`nmhw serve` as a process: SIGKILL after programming loses nothing; bad options are clear
errors."""

from __future__ import annotations

import ctypes
import os
import platform
import signal
import sys
from pathlib import Path

import pytest
import torch

from nmhw.cli import main

from .conftest import ServeProcess, remote


def test_sigkilled_server_restarts_with_the_same_weights(tmp_path, token_file):
    state_dir = tmp_path / "state"
    args = ("--backend", "quantized", "--cores", "2", "--seed", "7", "--state-dir", str(state_dir))
    server = ServeProcess(*args, "--port", "0", token_file=token_file)
    try:
        core = remote(server.url, core=1, timeout_s=5.0, retries=6)
        assert core.describe().backend == "quantized" and core.describe().weight_bits == 4
        w = torch.rand(256, 256) * 2 - 1
        core.program(w)
        core.program(torch.rand(10, 20), row=100, col=30)
        core.advance_time(120.0)
        programmed, state = core.read(), core.state_dict()
    finally:
        server.kill(signal.SIGKILL)
    assert (state_dir / "core-1.pt").exists()
    restarted = ServeProcess(*args, "--port", str(server.port), token_file=token_file)
    try:
        assert any("restored core(s) [1]" in line for line in restarted.lines)
        # The same client object, across the restart: its socket is renewed after a timeout.
        assert torch.equal(core.read(), programmed)
        after = core.state_dict()
        assert after["time_s"] == 120.0 and after["stats"] == state["stats"]
        assert torch.equal(after["generator"], state["generator"])
        for name, t in state["tensors"].items():
            assert torch.equal(after["tensors"][name], t), name
        core.close()
    finally:
        restarted.kill(signal.SIGTERM)
    assert restarted.proc.returncode == 0


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--backend", "ideal", "--backend-config", "[1]"], "JSON object"),
        (["--backend", "ideal", "--backend-config", "{"], "not JSON"),
        (["--backend", "ideal", "--backend-config", '{"g_max_uS": 1}'], "invalid configuration"),
        (["--backend", "nonesuch"], "no backend named"),
        (
            ["--backend", "ideal:g_max_uS=1"],
            "invalid configuration",
        ),  # a spec's options reach the config
        (["--backend", "ideal", "--cores", "0"], "--cores"),
        (["--backend", "ideal", "--token-file", "/nonexistent/token"], "token file"),
    ],
)
def test_bad_options_are_refused_before_serving(argv, message, capsys):
    assert main(["serve", "--port", "0", *argv]) == 1
    assert message in capsys.readouterr().err


@pytest.mark.slow
@pytest.mark.skipif(
    platform.machine() != "x86_64" or sys.platform != "linux",
    reason="tgkill by its x86-64 Linux number",
)
def test_sigterm_delivered_to_another_thread_still_stops_the_server(token_file):
    """Before: the main thread waited without a timeout, so a SIGTERM that the kernel handed to a
    worker thread only flagged the handler, and the server ran on (seen once under load)."""
    server = ServeProcess(
        "--backend", "ideal", "--cores", "1", "--port", "0", token_file=token_file
    )
    try:
        pid = server.proc.pid
        tids = [int(t) for t in os.listdir(f"/proc/{pid}/task") if int(t) != pid]
        comm = {t: Path(f"/proc/{pid}/task/{t}/comm").read_text().strip() for t in tids}
        workers = [t for t, name in comm.items() if name == "python"]
        tgkill = 234  # a signal to one thread: the kernel would pick any
        libc = ctypes.CDLL(None, use_errno=True)
        assert libc.syscall(tgkill, pid, workers[0], signal.SIGTERM) == 0
        assert server.proc.wait(timeout=10) == 0
    finally:
        server.kill()
