"""Shared fixtures: the Omniglot data directory and the authors' weights when the shared copy
exists."""

from __future__ import annotations

import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from l2l.models import omniglot_cnn

ROOT = Path(__file__).resolve().parents[1]
SHARED = ROOT.parent / "shared"
SHARED_OMNIGLOT = SHARED / "data" / "omniglot"


@pytest.fixture(scope="session")
def authors_checkpoints() -> Path:
    """The study authors' released weight pickles (../shared/authors-checkpoints); skip if
    absent."""
    folder = SHARED / "authors-checkpoints"
    if not (folder / "robot-eprop.pickle").is_file():
        pytest.skip("the authors' weights not found: place them in ../shared/authors-checkpoints")
    return folder


@pytest.fixture(scope="session")
def example_plugin_env(tmp_path_factory) -> dict[str, str]:
    """An environment in which the example plugin (examples/plugin_backend) is installed, in a
    private target directory rather than this environment, once per test session."""
    target = tmp_path_factory.mktemp("site")
    subprocess.run(
        [
            sys.executable,
            "-m",
            "pip",
            "install",
            "--quiet",
            "--no-deps",
            "--no-build-isolation",
            "--target",
            str(target),
            str(ROOT / "examples" / "plugin_backend"),
        ],
        check=True,
        capture_output=True,
        text=True,
    )
    return {
        **os.environ,
        "PYTHONPATH": os.pathsep.join([str(target), os.environ.get("PYTHONPATH", "")]),
    }


@pytest.fixture(scope="session")
def omniglot_dir() -> Path:
    """Omniglot zips: $NMHW_DATA_DIR/omniglot, else ../shared/data/omniglot; skip if absent."""
    env = os.environ.get("NMHW_DATA_DIR")
    for candidate in ([Path(env) / "omniglot", Path(env)] if env else []) + [SHARED_OMNIGLOT]:
        if (candidate / "images_background.zip").exists():
            return candidate
    pytest.skip(
        "Omniglot not found: set NMHW_DATA_DIR or place the zips in ../shared/data/omniglot"
    )


@pytest.fixture
def omniglot():
    """The study's Omniglot CNN, seeded, with non-zero conv biases."""
    torch.manual_seed(0)
    model = omniglot_cnn()
    for m in model.modules():  # non-zero biases, so the bias rows matter
        if isinstance(m, torch.nn.Conv2d):
            torch.nn.init.uniform_(m.bias, -0.2, 0.2)
    return model
