"""Saving and loading e-prop meta-training state (atomic, never unpickling code).

A training checkpoint holds everything a resumed run needs (networks, Adam, the task RNG,
the weight average, history, wall time). A *bundle* is the shippable form (< 5 MB): the networks
in float32 and the metadata (command, seed, iterations, wall time), without Adam's moments or the
weight average — it can be evaluated, or continued with ``l2l eprop train --init-from`` (Adam
starts afresh; resume a run directory to keep its moments).
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Any, Literal

import torch
from pydantic import BaseModel, Field

from l2l.eprop.config import TrainConfig
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.training import (
    CHECKPOINT_SCHEMA,
    check_checkpoint,
    load_checkpoint_file,
    load_weights,
    recorded,
)
from nmhw.errors import StateError
from nmhw.io import atomic_write_bytes, save_state

FORMAT = "l2l.eprop.checkpoint/1"
BUNDLED = Path(__file__).resolve().parent.parent / "checkpoints" / "eprop_binary.pt"
"""The meta-trained checkpoint that ships with the package."""

RECIPE_FIELDS = (
    "alif_threshold_gradient",
    "lsg_readout_init",
    "clamp_angles_in_loss",
    "adam_eps",
    "bf16_backward",
    "bf16_moments",
)
"""The training config's recipe fields (the authors' options and our speed-ups), shown together."""
LEGACY_RECIPE = {
    "lr_from_iteration": 0,
    "alif_threshold_gradient": True,
    "clamp_angles_in_loss": True,
    "adam_eps": 1e-8,
    "lsg_readout_init": "normal",
}
"""What a checkpoint from before these recipe fields trained with; a resume keeps it."""
VALIDATED = ("iteration", "loss", "rmse_base", "rmse_shoulder", "rmse_cm")
"""What a validation records into the history, after the prefix of the weights it scored."""
VALIDATION_PREFIX = {"iterate": "val_", "average": "val_average_"}
"""The weights each validation scores — the run's own, and their running average
(:mod:`l2l.eprop.averaging`) when it keeps one — and their keys' prefix in the history."""


class SavedAverage(BaseModel):
    """A checkpoint's running average of the weights (:mod:`l2l.eprop.averaging`)."""

    model_config = CHECKPOINT_SCHEMA

    iterations: int = Field(ge=0)
    relative: bool = Field(description="held as its bfloat16 offset from the weights")
    trainee: dict[str, torch.Tensor]
    lsg: dict[str, torch.Tensor]


class EpropCheckpoint(BaseModel):
    """What every e-prop checkpoint or bundle holds for the commands that read it."""

    model_config = CHECKPOINT_SCHEMA

    config: Annotated[TrainConfig, recorded("batch", "seed", "task")]
    trainee: dict[str, torch.Tensor]
    lsg: dict[str, torch.Tensor]
    optimizer: dict[str, Any] | None
    iteration: int = Field(ge=0)
    wall_time_s: float = Field(ge=0)
    history: dict[str, list[float]]
    task_rng: torch.Tensor | None
    commands: list[dict[str, Any] | str] = []
    history_pending: dict[str, list[float]] = {}
    best_validation: dict[str, float | str] | None = None
    average: SavedAverage | None = None
    weights: Literal["iterate", "average"] = Field(
        "iterate", description="what the networks are: the run's weights or their average"
    )


def stored(state: dict[str, Any]) -> dict[str, Any]:
    """``state`` as its file holds it: the history as float32 tensors, under half the size of
    pickled floats (at 100,000 iterations, 0.34 MB against 0.75; the study run's checkpoint
    stays under 10 MB). :func:`read_checkpoint` gives lists again."""
    history = {k: torch.tensor(v, dtype=torch.float32) for k, v in state["history"].items()}
    return {**state, "history": history}


def read_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint or bundle at ``path``, its fields checked once here for every command."""
    state = load_checkpoint_file(path, "l2l eprop import")
    if not isinstance(state, dict) or state.get("format") != FORMAT:
        raise StateError(f"{path}: not an e-prop checkpoint (expected format {FORMAT})")
    if isinstance(history := state.get("history"), dict):  # files from before: lists already
        state["history"] = {
            k: v.tolist() if isinstance(v, torch.Tensor) and v.dim() == 1 else v
            for k, v in history.items()
        }
    return check_checkpoint(state, EpropCheckpoint, str(path))


def commands_of(state: dict[str, Any]) -> list[Any]:
    """The state's command history; checkpoints from before it had one kept only ``command``."""
    return state.get("commands") or ([state["command"]] if state.get("command") else [])


def describe(state: dict[str, Any]) -> dict[str, Any]:
    """What ``l2l eprop info`` shows: the recipe, progress, the rate in use and the provenance."""
    config = state.get("config", {})
    facts = {
        "iteration": state.get("iteration"),
        "wall_time_h": round(state.get("wall_time_s", 0.0) / 3600, 2),
        "batch": config.get("batch"),
        "lr_in_use": state.get("lr"),
        "lr_schedule": {
            k: config.get(k) for k in ("lr", "lr_from_iteration", "lr_decay", "lr_decay_every")
        },
        "task": config.get("task"),
        "recipe": {k: config.get(k) for k in RECIPE_FIELDS},
        "resumable": state.get("optimizer") is not None,
        "commands": commands_of(state),
        "imported_from": config.get("imported_from"),
    }
    if state.get("best_validation"):
        facts["best_validation"] = state["best_validation"]
    if state.get("average"):
        facts["weight_average"] = {
            "iterations": state["average"]["iterations"],
            "decay": config.get("weight_average_decay"),
        }
    history = state.get("history", {})
    for weights, prefix in VALIDATION_PREFIX.items():
        if history.get(f"{prefix}iteration"):
            fact = "last_validation" + ("_average" if weights == "average" else "")
            facts[fact] = {k: history[prefix + k][-1] for k in VALIDATED if prefix + k in history}
    return facts


def networks_from(state: dict[str, Any]) -> tuple[Trainee, LearningSignalGenerator]:
    """The trainee and LSG a checkpoint holds."""
    trainee, lsg = Trainee(), LearningSignalGenerator()
    for network, weights in ((trainee, state["trainee"]), (lsg, state["lsg"])):
        load_weights(network, weights, "the checkpoint's networks are not e-prop's")
    return trainee, lsg


def bundle(state: dict[str, Any], path: str | os.PathLike[str]) -> Path:
    """Write the shippable form of a training checkpoint, and its metadata beside it as JSON."""
    path = save_state(stored({**state, "optimizer": None, "average": None}), path)
    meta = {
        k: state.get(k) for k in ("command", "commands", "iteration", "wall_time_s", "world_size")
    }
    meta |= {k: state[k] for k in ("lr", "weights") if k in state}
    meta["imported_from"] = state["config"].get("imported_from")
    meta |= {
        "seed": state["config"]["seed"],
        "batch": state["config"]["batch"],
        "encoding": state["config"]["task"]["encoding"],
        "format": FORMAT,
    }
    atomic_write_bytes(path.with_suffix(".json"), (json.dumps(meta, indent=2) + "\n").encode())
    return path
