"""The examples run on any backend: a third-party plugin and a chip behind `nmhw serve`, each
named in their output."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.remote.conftest import TOKEN, thread_server

ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture(scope="module")
def plugin_env(example_plugin_env) -> dict[str, str]:
    return {**example_plugin_env, "OMP_NUM_THREADS": "1", "COLUMNS": "160"}


def _run(env, *argv) -> str:
    done = subprocess.run(
        [sys.executable, *argv],
        env=env,
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert done.returncode == 0, done.stderr[-3000:]
    return done.stdout


@pytest.mark.slow
def test_examples_run_on_a_plugin_and_on_a_served_chip(plugin_env, omniglot_dir, tmp_path):
    token = tmp_path / "token"
    token.write_text(TOKEN + "\n")
    env = {**plugin_env, "NMHW_DATA_DIR": str(omniglot_dir)}
    with thread_server("pcm", cores=2) as server:
        remote = f"remote:url={server.url},token_file={token},fresh_session=true"
        host = server.url.removeprefix("tcp://")
        out = _run(
            env,
            "examples/maml_omniglot.py",
            "--tasks",
            "1",
            "--backend",
            "noisy",
            "--backend",
            remote,
        )
        assert "noisy" in out and f"pcm @ {host}" in out and "step 4" in out
        plot = tmp_path / "paths.png"
        out = _run(
            env,
            "examples/eprop_robot_arm.py",
            "--trajectories",
            "1",
            "--backend",
            "noisy",
            "--backend",
            remote,
            "--plot",
            str(plot),
        )
        assert "software" in out and "noisy" in out and f"pcm @ {host}" in out
        assert plot.stat().st_size > 10_000


def test_example_help_names_the_defaults(plugin_env):
    for example in ("examples/maml_omniglot.py", "examples/eprop_robot_arm.py"):
        out = _run(plugin_env, example, "--help")
        assert "--backend NAME[:KEY=VALUE,...]" in out and "noisy" in out and "(default:" in out
