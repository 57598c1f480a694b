"""The task family: reach along a random smooth joint-velocity trajectory (SPEC §4, §4a).

A task is a target: angular velocities ω (T, 2) of base and shoulder from a Wiener process
smoothed by a normalised periodic Hann window, the joint angles they integrate to, and the
end effector's path. The learning-signal generator sees the path as spikes of a position code;
both networks see the same 5-neuron clock.

Safeguard **[interp]** (SPEC §4a): the authors' code clips angles at the joint limits, after
which the target velocity and the clipped position disagree; we instead reject a joint's
trajectory that would leave the safe range and draw it again, so every target is executable.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Literal

import torch
from pydantic import BaseModel, ConfigDict, Field, model_validator

from l2l.robot import INTEGRATION_STEP, JOINT_LIMITS_RAD, forward_kinematics, workspace_bounds
from nmhw.errors import ConfigError

CLOCK_NEURONS = 5
CLOCK_PERIOD_STEPS = 10
"""Clock and one-hot position neurons fire at 100 Hz: every 10th 1 ms step."""
CLOCK_WINDOW_STEPS = 50
"""Each clock neuron is active for 50 ms, one after another."""
POSITION_NEURONS_PER_AXIS = 16
LSG_INPUTS = CLOCK_NEURONS + 3 * POSITION_NEURONS_PER_AXIS
"""The LSG's input neurons: the clock and the target position's code on each of 3 axes."""
MAX_TRAJECTORIES = 1024
"""The most targets one batch draws: they run at once, about 4 MB each (1,024: 4 GB)."""


class TaskConfig(BaseModel):
    """How targets are drawn and shown to the learning-signal generator."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    steps: int = Field(250, ge=CLOCK_NEURONS, le=1000, description="1 ms steps per run")
    increment_std: float = Field(0.65 * math.sqrt(0.01), gt=0, description="Wiener step std, rad/s")
    hann_length: int = Field(120, ge=2, description="smoothing window length M, steps")
    encoding: Literal["onehot", "binary"] = Field(
        "onehot",
        description="position code: 16 one-hot regions per axis, or the authors' 16-bit "
        "binary code (least significant bit first)",
    )
    resample_unsafe: bool = Field(True, description="redraw targets that leave the joint limits")

    @model_validator(mode="after")
    def _window_fits_the_run(self) -> TaskConfig:
        if self.hann_length > self.steps:
            raise ValueError(
                f"the smoothing window (hann_length {self.hann_length} steps) is longer than a "
                f"run ({self.steps} steps): give at least {self.hann_length} steps or a shorter "
                "window"
            )
        return self


@dataclass(frozen=True)
class TaskBatch:
    """A batch of targets (B trajectories of T steps)."""

    omega: torch.Tensor  # (B, T, 2) target angular velocities, rad/s
    angles: torch.Tensor  # (B, T, 2) target joint angles, rad
    position_m: torch.Tensor  # (B, T, 3) target end-effector path
    lsg_input: torch.Tensor  # (B, T, 53) clock + position code spikes

    def to(self, device: torch.device | str) -> TaskBatch:
        return TaskBatch(
            *(t.to(device) for t in (self.omega, self.angles, self.position_m, self.lsg_input))
        )

    def select(self, index: slice | torch.Tensor) -> TaskBatch:
        """The trajectories at ``index`` (a slice or index tensor)."""
        return TaskBatch(
            *(t[index] for t in (self.omega, self.angles, self.position_m, self.lsg_input))
        )

    def __len__(self) -> int:
        return self.omega.shape[0]


def clock(steps: int = 250) -> torch.Tensor:
    """(T, 5): neuron k fires at t = 50k + {0, 10, 20, 30, 40} ms — the same in every trial.

    Each neuron's window is 50 steps whatever T is (the authors' 249-step trials end with neuron 4
    at 200…240 ms, as 250-step ones do); past 250 steps the neurons take turns again.
    """
    t = torch.arange(steps)
    x = torch.zeros(steps, CLOCK_NEURONS)
    firing = t % CLOCK_PERIOD_STEPS == 0
    x[t[firing], (t[firing] // CLOCK_WINDOW_STEPS) % CLOCK_NEURONS] = 1.0
    return x


def hann_smooth(raw: torch.Tensor, length: int) -> torch.Tensor:
    """Correlate (…, T) with a periodic Hann window normalised to sum 1 (SPEC §4a).

    **[interp]** The front is padded with ⌊M/2⌋ zeros (so a target starts from rest) and the back
    with the reversed last M − 1 − ⌊M/2⌋ values, giving an output as long as the input.
    """
    window = torch.hann_window(length, periodic=True, dtype=raw.dtype)
    window = window / window.sum()
    front = length // 2
    back = length - 1 - front
    tail = raw[..., raw.shape[-1] - back :].flip(-1)
    padded = torch.cat([raw.new_zeros(*raw.shape[:-1], front), raw, tail], dim=-1)
    return padded.unfold(-1, length, 1) @ window


def _velocities(n: int, config: TaskConfig, generator: torch.Generator) -> torch.Tensor:
    """(n, T) smoothed Wiener velocities, W₀ = 0, clipped to [−π, π]."""
    steps = torch.randn(n, config.steps - 1, generator=generator, dtype=torch.float64)
    raw = torch.cat([steps.new_zeros(n, 1), torch.cumsum(steps * config.increment_std, -1)], -1)
    return hann_smooth(raw, config.hann_length).clamp(-math.pi, math.pi)


def _joint_targets(
    n: int, limit: float, config: TaskConfig, generator: torch.Generator
) -> torch.Tensor:
    """(n, T) velocities of one joint whose integrated angle stays within ±limit."""
    if not config.resample_unsafe:
        return _velocities(n, config, generator)
    kept: list[torch.Tensor] = []
    have = 0
    for _ in range(1000):
        omega = _velocities(2 * (n - have) + 8, config, generator)
        safe = (INTEGRATION_STEP * torch.cumsum(omega, -1)).abs().amax(-1) <= limit
        kept.append(omega[safe][: n - have])
        have += kept[-1].shape[0]
        if have == n:
            return torch.cat(kept)
    raise ConfigError(
        "could not draw safe targets; the task settings leave almost no safe trajectory "
        f"(steps {config.steps}: the study's runs have 250, the authors' 249)"
    )


def position_code(position_m: torch.Tensor, encoding: str) -> torch.Tensor:
    """(…, T, 48) spikes that encode the end-effector path (…, T, 3)."""
    n = POSITION_NEURONS_PER_AXIS
    if encoding == "onehot":
        lo, hi = (b.to(position_m) for b in workspace_bounds())
        region = ((position_m - lo) / (hi - lo) * n).floor().clamp(0, n - 1).long()
        code = torch.nn.functional.one_hot(region, n).to(position_m.dtype)  # (…, T, 3, 16)
        steps = position_m.shape[-2]
        firing = (torch.arange(steps) % CLOCK_PERIOD_STEPS == 0).to(position_m)
        code = code * firing.view(steps, 1, 1)
    elif encoding == "binary":
        # Bits above the 16th are dropped, as in the authors' code: with the shoulder raised the
        # tip's z reaches 1.18 m, whose codes are those of −1…−0.82 m, a height the arm never
        # reaches (a saturated code would give every height above 1 m one pattern).
        value = ((position_m + 1.0) * 2**15).floor().long() % 2**n
        bits = 2 ** torch.arange(n)  # neuron k carries bit k, least significant first (SPEC §4a)
        code = ((value.unsqueeze(-1) // bits) % 2).to(position_m.dtype)
    else:
        raise ValueError(f"unknown position encoding {encoding!r}; use 'onehot' or 'binary'")
    return code.flatten(-2)


def sample_tasks(n: int, generator: torch.Generator, config: TaskConfig | None = None) -> TaskBatch:
    """Draw ``n`` targets with ``generator`` (CPU, float32; default settings unless ``config``)."""
    config = config or TaskConfig()
    omega = torch.stack(
        [_joint_targets(n, limit, config, generator) for limit in JOINT_LIMITS_RAD], dim=-1
    )
    angles = INTEGRATION_STEP * torch.cumsum(omega, dim=-2)
    position = forward_kinematics(angles)
    lsg_input = torch.cat(
        [clock(config.steps).expand(n, -1, -1), position_code(position.float(), config.encoding)],
        -1,
    )
    return TaskBatch(omega.float(), angles.float(), position.float(), lsg_input)
