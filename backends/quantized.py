"""``quantized``: weights on a signed few-bit grid with unbiased stochastic rounding.

The study's "4 bit" abstraction of a PCM cell without the device physics. Each programmed
block has, per column, a step ``s = max|w| / (2^(b-1) - 1)``; a weight becomes ``k·s`` with
integer ``k ∈ [-(2^(b-1) - 1), 2^(b-1) - 1]`` chosen as ``floor(w/s + u)``, ``u ~ U[0, 1)``, so
``E[k·s] = w`` (unbiased) and a column holds at most ``2^b - 1`` levels, symmetric about 0 (the
grid's extra negative code would never be reached). Inputs and outputs are exact.
"""

from __future__ import annotations

import torch
from pydantic import Field

from nmhw import CoreConfig, SimulatedCore, hookimpl


class QuantizedConfig(CoreConfig):
    weight_bits: int = Field(4, ge=2, le=16, description="signed weight resolution in bits")


class QuantizedCore(SimulatedCore):
    """Signed 4-bit (configurable) weights per column, stochastic rounding, exact I/O."""

    name = "quantized"
    Config = QuantizedConfig
    state_tensors = ("levels", "step")

    def __init__(self, config=None, *, seed=None):
        super().__init__(config, seed=seed)
        self.levels = torch.zeros(self.shape, dtype=torch.int16, device=self.device)
        self.step = torch.zeros(self.shape, dtype=torch.float32, device=self.device)

    def describe(self):
        return self.make_description(weight_bits=self.config.weight_bits)

    def _program(self, weights, rows, cols, mask):
        top = 2 ** (self.config.weight_bits - 1) - 1
        step = weights.abs().amax(dim=0, keepdim=True) / top
        step = torch.where(step > 0, step, torch.ones_like(step))
        noise = torch.rand(weights.shape, generator=self.generator, device=self.device)
        k = torch.floor(weights / step + noise).clamp(-top, top).to(torch.int16)
        # Each cell keeps the step it was written with: cells outside the mask stay untouched.
        self.levels[rows, cols] = torch.where(mask, k, self.levels[rows, cols])
        step_full = step.expand_as(weights)
        self.step[rows, cols] = torch.where(mask, step_full, self.step[rows, cols])

    def _read(self, rows, cols):
        return self.levels[rows, cols].to(torch.float32) * self.step[rows, cols]

    def _matvec(self, x, rows, cols):
        return x @ self._read(rows, cols)

    def _drift_correct(self):
        return None


@hookimpl
def nmhw_register_backends():
    return [QuantizedCore]
