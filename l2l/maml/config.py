"""The settings of one MAML meta-training run, as its checkpoints record them."""

from __future__ import annotations

from typing import Literal

from pydantic import BaseModel, ConfigDict, Field

from l2l.models import NetworkConfig
from l2l.omniglot.data import Resize
from l2l.omniglot.tasks import MAX_TASKS
from l2l.provenance import ImportedWeights


class TrainConfig(BaseModel):
    """One meta-training run (defaults: SPEC §3, except where the CLI scales them down)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    bits: Literal[32, 4] = Field(32, description="32: float weights; 4: stochastic 4-bit forward")
    weight_noise: float = Field(
        0.0,
        ge=0.0,
        le=1.0,
        description="σ of forward-pass weight noise, relative to each output channel's max|w| "
        "(0: off)",
    )
    iterations: int = Field(30_000, ge=0)
    meta_batch: int = Field(40, ge=1, le=MAX_TASKS)
    ways: int = Field(5, ge=2)
    shots: int = Field(5, ge=1)
    queries: int = Field(5, ge=1)
    inner_steps: int = Field(4, ge=0, le=1000)
    inner_lr: float = Field(0.1, gt=0)
    meta_lr: float = Field(1e-3, gt=0)
    first_order: bool = False
    adapt: str = "head"
    split: Literal["background", "finn"] = "background"
    seed: int = 0
    val_every: int = Field(250, ge=0, description="iterations between validations (0: never)")
    val_tasks: int = Field(100, ge=1, le=MAX_TASKS)
    resize: Resize = Field(
        "pil-bilinear", description="how the 105 × 105 images become 28 × 28 (data.RESIZES)"
    )
    network: NetworkConfig = NetworkConfig()
    imported_from: ImportedWeights | None = Field(
        None, description="weights trained elsewhere and imported (`l2l maml import`), not here"
    )
