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

import nmhw
from nmhw.cli import main
from nmhw.cli import serve as serve_cli
from nmhw.io import save_state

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
    ],
)
def test_bad_options_are_refused_before_serving(argv, message, capsys):
    assert main(["serve", "--port", "0", *argv]) == 1
    assert message in capsys.readouterr().err


@pytest.fixture
def never_serve(monkeypatch):
    """A command that would start serving fails the test at once instead of serving for good."""

    def start(self):
        raise AssertionError("the server started")

    monkeypatch.setattr(serve_cli.CoreServer, "start", start)


@pytest.mark.parametrize(
    ("argv", "message"),
    [
        (["--port", "70000"], "argument --port: must be an integer from 0 to 65,535, got 70000"),
        (["--port", "-1"], "argument --port: must be an integer from 0 to 65,535, got -1"),
        (["--port", "x"], "argument --port: 'x' is not an integer"),
        (
            ["--seed", "99999999999999999999999"],
            "argument --seed: must be an integer from 0 to 2**63 - 1, got 9999",
        ),
        (["--seed", "-1"], "argument --seed: must be an integer from 0 to 2**63 - 1, got -1"),
        (["--max-message-mib", "nan"], "argument --max-message-mib: must be above 0"),
        (["--max-message-mib", "inf"], "argument --max-message-mib: must be above 0"),
        (["--max-message-mib", "0"], "argument --max-message-mib: must be above 0"),
        (["--cores", "0"], "argument --cores: must be an integer from 1 to 256, got 0"),
        (["--cores", "100000"], "argument --cores: must be an integer from 1 to 256"),
        (["--token-file", "/nonexistent/token"], "argument --token-file: /nonexistent/token: no"),
        (  # before: "Invalid certificate file", as if it were malformed
            ["--curve-secret-key-file", "/nonexistent/key"],
            "argument --curve-secret-key-file: /nonexistent/key: no such file",
        ),
    ],
)
def test_numbers_out_of_range_are_argparse_errors(argv, message, capsys, never_serve):
    """Before: nan and inf sizes and a 23-digit seed were tracebacks, and port 70000 printed
    tcp://127.0.0.1:70000 while listening on 4464."""
    with pytest.raises(SystemExit) as exit_:
        main(["serve", "--backend", "ideal", *argv])
    err = capsys.readouterr().err
    assert exit_.value.code == 2 and message in err and "Traceback" not in err


def test_a_state_dir_that_cannot_be_served_is_a_one_line_error(tmp_path, capsys, never_serve):
    """Before: a file as --state-dir started serving; a state whose clock overflows stopped the
    start with a traceback."""
    not_a_dir = tmp_path / "file"
    not_a_dir.write_text("")
    argv = ["serve", "--port", "0", "--backend", "ideal", "--state-dir"]
    assert main([*argv, str(not_a_dir)]) == 1
    assert f"{not_a_dir} is not a writable directory" in capsys.readouterr().err
    state = nmhw.create_core("ideal", seed=0).state_dict()
    state["time_s"] = 10**400
    save_state(state, tmp_path / "state" / "core-0.pt")
    assert main([*argv, str(tmp_path / "state")]) == 1
    err = capsys.readouterr().err
    assert "error: cannot restore core 0" in err and len(err.strip().splitlines()) == 1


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
