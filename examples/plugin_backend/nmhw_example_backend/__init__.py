"""A third-party nmhw backend in one file: exact weights, Gaussian noise on every output.

Install it (``pip install ./examples/plugin_backend``) and ``nmhw backends`` lists ``noisy``;
``nmhw.create_core("noisy", output_noise_std=0.01)`` builds one.
"""

from __future__ import annotations

import torch
from pydantic import Field

from nmhw import CoreConfig, SimulatedCore, hookimpl


class NoisyConfig(CoreConfig):
    output_noise_std: float = Field(0.01, ge=0, description="output noise, in weight units")


class NoisyCore(SimulatedCore):
    """Exact weights with additive Gaussian output noise (a third-party example)."""

    name = "noisy"
    Config = NoisyConfig
    state_tensors = ("weights",)

    def __init__(self, config=None, *, seed=None):
        super().__init__(config, seed=seed)
        self.weights = torch.zeros(self.shape, device=self.device)

    def describe(self):
        # Not exact: tells planners and the conformance kit to expect noise.
        return self.make_description(output_bits=32)

    def _program(self, weights, rows, cols, mask):
        self.weights[rows, cols] = torch.where(mask, weights, self.weights[rows, cols])

    def _read(self, rows, cols):
        return self.weights[rows, cols].clone()

    def _matvec(self, x, rows, cols):
        y = x @ self.weights[rows, cols]
        noise = torch.randn(y.shape, generator=self.generator, device=self.device)
        return y + self.config.output_noise_std * noise

    def _drift_correct(self):
        pass


@hookimpl
def nmhw_register_backends():
    return [NoisyCore]
