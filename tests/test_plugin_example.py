"""A separately installed distribution registers a backend without any change to nmhw."""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

EXAMPLE = Path(__file__).resolve().parents[1] / "examples" / "plugin_backend"


def test_listed_by_nmhw_backends(example_plugin_env):
    out = subprocess.run(
        [sys.executable, "-m", "nmhw", "backends", "--json"],
        env=example_plugin_env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    by_name = {b["name"]: b for b in json.loads(out)}
    assert by_name["noisy"]["distribution"] == "nmhw-example-backend"
    assert by_name["noisy"]["origin"] == "nmhw-example-backend 0.1.0"
    assert "ideal" in by_name


def test_usable_through_create_core_and_passes_conformance(example_plugin_env):
    code = (
        "import torch, nmhw\n"
        "core = nmhw.create_core('noisy', seed=0, output_noise_std=0.0, rows=8, cols=4)\n"
        "w = torch.arange(32.).reshape(8, 4)\n"
        "core.program(w)\n"
        "assert torch.equal(core.matvec(torch.ones(1, 8)), torch.ones(1, 8) @ w)\n"
        "print(type(core).__module__)\n"
    )
    out = subprocess.run(
        [sys.executable, "-c", code],
        env=example_plugin_env,
        capture_output=True,
        text=True,
        check=True,
    ).stdout
    assert out.strip() == "nmhw_example_backend"
    result = subprocess.run(
        [sys.executable, "-m", "pytest", "-q", "-p", "no:cacheprovider", str(EXAMPLE / "tests")],
        env=example_plugin_env,
        capture_output=True,
        text=True,
        cwd=EXAMPLE,
        check=False,
    )
    assert result.returncode == 0, result.stdout + result.stderr
