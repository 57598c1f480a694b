"""``ideal``: an exact floating-point crossbar, the software reference for every other backend."""

from __future__ import annotations

import torch

from nmhw import SimulatedCore, hookimpl


class IdealCore(SimulatedCore):
    """Exact float32 weights, exact inputs and outputs, no drift."""

    name = "ideal"
    state_tensors = ("weights",)

    def __init__(self, config=None, *, seed=None):
        super().__init__(config, seed=seed)
        self.weights = torch.zeros(self.shape, dtype=torch.float32, device=self.device)

    def _program(self, weights, rows, cols, mask):
        block = self.weights[rows, cols]
        block[mask] = weights[mask]

    def _read(self, rows, cols):
        return self.weights[rows, cols].clone()

    def _matvec(self, x, rows, cols):
        return x @ self.weights[rows, cols]

    def _drift_correct(self):
        return None


@hookimpl
def nmhw_register_backends():
    return [IdealCore]
