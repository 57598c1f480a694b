import json
import subprocess
import sys

from nmhw.cli import main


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
