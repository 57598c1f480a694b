import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

from nmhw.cli import main

REPO = Path(__file__).resolve().parents[1]


def test_backends_json_lists_the_builtins(capsys):
    assert main(["backends", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    by_name = {b["name"]: b for b in listed}
    assert {"ideal", "quantized"} <= set(by_name)
    assert by_name["ideal"]["origin"] == "built-in"


def test_backends_table(capsys):
    assert main(["backends"]) == 0
    out = capsys.readouterr().out
    assert "ideal" in out and "quantized" in out


def test_console_script_runs_with_json_logs():
    result = subprocess.run(
        [sys.executable, "-m", "nmhw", "--log-json", "--log-level", "debug", "backends", "--json"],
        capture_output=True,
        text=True,
        check=True,
    )
    assert json.loads(result.stdout)  # logs go to stderr, never into the JSON on stdout


@pytest.mark.parametrize("unbuffered", [False, True])
@pytest.mark.parametrize(
    "command",
    [
        ["-m", "nmhw", "backends"],  # drawn by rich
        ["-m", "l2l.cli", "eprop", "info", str(REPO / "l2l/checkpoints/eprop_binary.pt")],  # print
    ],
)
def test_a_reader_that_leaves_early_ends_the_command_quietly(command, unbuffered):
    """``nmhw backends | head -1``: the reader closes the pipe; exit code 1, no traceback."""
    read_end, write_end = os.pipe()
    os.close(read_end)  # the reader has gone before the first write
    try:
        env = {k: v for k, v in os.environ.items() if k != "PYTHONUNBUFFERED"}
        if unbuffered:
            env["PYTHONUNBUFFERED"] = "1"
        result = subprocess.run(
            [sys.executable, *command],
            stdout=write_end,
            stderr=subprocess.PIPE,
            text=True,
            env=env,
        )
    finally:
        os.close(write_end)
    assert result.returncode == 1
    assert "Traceback" not in result.stderr and "BrokenPipe" not in result.stderr


def test_a_broken_pipe_that_is_not_stdout_stays_an_error(capfd):
    """Only a closed output is quiet: another pipe or socket breaking is a real failure."""
    import argparse

    from nmhw.cli.app import run

    def broken(args):
        raise BrokenPipeError("a peer went away")

    parser = argparse.ArgumentParser(prog="tool")
    parser.add_argument("--log-level", default="warning")
    parser.add_argument("--log-json", action="store_true")
    parser.set_defaults(func=broken, command="cmd")
    with pytest.raises(BrokenPipeError, match="a peer went away"):
        run(parser, [])
