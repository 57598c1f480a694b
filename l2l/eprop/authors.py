"""The authors' released natural e-prop weights as one of our bundles (issue 16).

Their pickle holds six arrays, rows presynaptic (``z @ W``), the LSG's 560 LIF neurons before
its 240 ALIF ones, as in our networks. The bundle records what they need as config fields —
their 16-bit binary code (least significant bit first), 249-step trials, their recipe — and
where they came from, so every ``evaluate``, ``report`` and example takes it like our own.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import torch

from l2l.authors import read_authors_weights
from l2l.eprop.checkpoint import FORMAT, bundle
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.train import TrainConfig, untrained_state
from l2l.provenance import ImportedWeights
from l2l.training import command_history
from nmhw.errors import StateError

AUTHORS_PATH = "online_learning_robot/checkpoints/pretrained-weights.pickle"
SHAPES = {
    "W_in_lsg": (53, 800),
    "W_rec_lsg": (800, 800),
    "W_out_lsg": (800, 250),
    "W_in_trainee": (5, 250),
    "W_rec_trainee": (250, 250),
    "W_out_trainee": (250, 2),
}


def authors_state(path: str | os.PathLike[str]) -> dict[str, Any]:
    """A checkpoint state (no optimizer) holding the authors' networks and their recipe."""
    path = Path(path)
    weights = read_authors_weights(path)
    shapes = {k: tuple(v.shape) for k, v in weights.items()}
    if shapes != SHAPES:
        raise StateError(
            f"{path}: not the authors' robot-arm weights (variables {shapes}, expected {SHAPES})"
        )
    w = {k: torch.from_numpy(v) for k, v in weights.items()}
    trainee, lsg = Trainee(), LearningSignalGenerator()
    with torch.no_grad():
        trainee.synapses.weight.copy_(torch.cat([w["W_in_trainee"], w["W_rec_trainee"]]).T)
        trainee.readout.copy_(w["W_out_trainee"])
        lsg.w_in.copy_(w["W_in_lsg"])
        lsg.w_rec.copy_(w["W_rec_lsg"])
        lsg.w_out.copy_(w["W_out_lsg"])
    # the defaults are the authors' recipe (binary code, 249 steps); the source is a config field
    config = TrainConfig(imported_from=ImportedWeights.of(path, AUTHORS_PATH))
    return {
        "format": FORMAT,
        "config": config.model_dump(),
        "command": "",
        "commands": [],
        **untrained_state(trainee, lsg),
    }


def import_authors(
    path: str | os.PathLike[str], out: str | os.PathLike[str], command: str = ""
) -> Path:
    """Write the authors' weights at ``path`` as a bundle at ``out``."""
    state = authors_state(path)
    state["command"] = command
    state["commands"] = command_history([], 0, command)
    return bundle(state, out)
