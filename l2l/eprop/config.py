"""The e-prop meta-training recipe, as its checkpoints record it."""

from __future__ import annotations

from pydantic import BaseModel, ConfigDict, Field

from l2l.eprop.networks import ReadoutInit
from l2l.eprop.task import MAX_TRAJECTORIES, TaskConfig
from l2l.provenance import ImportedWeights

AUTHORS_TASK = TaskConfig(steps=249, encoding="binary")
"""The trials of the authors' code: 249 steps, their 16-bit binary position code."""


class TrainConfig(BaseModel):
    """The meta-training recipe. Defaults follow the authors' code (SPEC §4a), which produced
    their released weights; each difference from the study's text is a field."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    iterations: int = Field(100_000, ge=1, description="outer iterations in total")
    batch: int = Field(90, ge=1, description="trajectories per outer iteration")
    lr: float = Field(1.5e-3, gt=0, description="Adam's rate at iteration lr_from_iteration")
    lr_from_iteration: int | None = Field(
        None,
        ge=0,
        description="where the rate is lr and its decay starts (None: where this run "
        "starts, or the resumed state's own point if it ran at this lr)",
    )
    lr_decay: float = Field(0.99, gt=0, le=1)
    lr_decay_every: int = Field(500, ge=1, description="iterations between lr decays")
    adam_eps: float = Field(
        1e-7, gt=0, description="Adam's ε (the authors' Keras value; torch's is 1e-8)"
    )
    seed: int = 0
    task: TaskConfig = AUTHORS_TASK
    alif_threshold_gradient: bool = Field(
        False,
        description="let the spike's gradient reach the LSG's adaptive thresholds "
        "(the authors stop it)",
    )
    lsg_readout_init: ReadoutInit = Field(
        "glorot_uniform", description="the LSG readout's initialisation"
    )
    clamp_angles_in_loss: bool = Field(
        False, description="clip the integrated predicted angles at the joint limits in the loss"
    )
    bf16_backward: bool = Field(
        False, description="the LSG's backward recurrence in bfloat16 (faster with AMX; not exact)"
    )
    checkpoint_every_s: float = Field(180.0, gt=0, description="seconds between checkpoints")
    val_every: int = Field(
        250, ge=0, description="iterations between validations on fixed targets (0: never)"
    )
    val_trajectories: int = Field(
        64, ge=1, le=MAX_TRAJECTORIES, description="the validation's targets"
    )
    weight_average_decay: float = Field(
        0.9995,
        ge=0,
        lt=1,
        description="per iteration: a running average of the weights, the mean of the iterates "
        "since it started up to about 1/(1 - decay) of them, validated beside them (0: none; "
        "l2l/eprop/averaging.py)",
    )
    imported_from: ImportedWeights | None = Field(
        None, description="the released weights this state started from (l2l eprop import)"
    )
    bf16_moments: bool = Field(
        False,
        description="save Adam's moments, and the weight average's offset from the weights, in "
        "bfloat16 (a checkpoint under 10 MB; a resume is then not bitwise exact)",
    )

    def lr_at(self, iteration: int) -> float:
        """Adam's rate for ``iteration``: lr at lr_from_iteration, ×lr_decay every
        lr_decay_every."""
        start = self.lr_from_iteration or 0
        return self.lr * self.lr_decay ** (max(iteration - start, 0) // self.lr_decay_every)
