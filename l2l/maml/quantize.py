"""The study's "4 bit" weights: stochastic rounding in the forward pass, straight-through backward.

    w_q = clip(round(8 w + u), -8, 7) / 8,   u ~ U(-1/2, 1/2)

i.e. 16 levels k/8, k = -8…7, unbiased inside the range (SPEC §3a). The gradient passes
through as if w_q = w, so meta-training learns weights that work after rounding.
"""

from __future__ import annotations

import torch

LEVELS_PER_UNIT = 8
K_MIN, K_MAX = -8, 7
GRID_TOP = K_MAX / LEVELS_PER_UNIT
"""The largest level (0.875): where :func:`~l2l.models.rescale_conv_channels` puts a float
model's large weights when a 4-bit run starts from it."""
GRID_FIT_QUANTILE = 0.95
"""Which |w| of each conv channel lands on ``GRID_TOP``; the rest clips. Of the 95th and 99th
percentiles and the max, the 95th kept the bundled 32-bit + noise model most accurate at its
nearest levels before any fine-tuning (``l2l maml evaluate --rounding nearest``)."""
ROUNDINGS = ("stochastic", "nearest")
"""How 4-bit weights meet the grid when programmed for evaluation
(``l2l maml evaluate --rounding``)."""


def _on_grid(scaled: torch.Tensor) -> torch.Tensor:
    return torch.clamp(torch.round(scaled), K_MIN, K_MAX) / LEVELS_PER_UNIT


def stochastic_round_4bit(
    w: torch.Tensor, generator: torch.Generator | None = None
) -> torch.Tensor:
    """``w`` on the 4-bit grid (values only, no gradient)."""
    u = torch.rand(w.shape, generator=generator, device=w.device, dtype=w.dtype) - 0.5
    return _on_grid(LEVELS_PER_UNIT * w + u)


def nearest_round_4bit(w: torch.Tensor) -> torch.Tensor:
    """``w`` at the nearest level of the 4-bit grid: deterministic, for deployment, where one
    stochastic draw per programming is noise the chip adds on top of its own."""
    return _on_grid(LEVELS_PER_UNIT * w)


def quantize_ste(w: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    """Forward: the 4-bit stochastic rounding of ``w``; backward: identity."""
    return w + (stochastic_round_4bit(w.detach(), generator) - w).detach()
