"""The two spiking networks of natural e-prop (SPEC §4, §4a).

* :class:`Trainee` — 250 LIF neurons driven by the clock, a leaky linear readout of the base's
  and shoulder's angular velocities. Its input and recurrent weights form **one** MVM,
  ``synapses = nn.Linear(5 + 250, 250)`` applied to u_t = [x_t, z_{t−1}], so the deployment
  stack maps exactly them onto one core; the readout is a plain parameter and stays on the host.
* :class:`LearningSignalGenerator` — 800 neurons (560 LIF, 240 ALIF) that see the clock and the
  target's position code and emit 250 learning signals through a leaky readout.
"""

from __future__ import annotations

import math
from typing import Literal

import torch
from torch import nn

from l2l.eprop.eligibility import leaky_filter
from l2l.eprop.neurons import READOUT_TAU_MS, NeuronGroup, decay, no_autapses
from l2l.eprop.recurrent import spike_readout, spiking_run
from l2l.eprop.task import CLOCK_NEURONS, LSG_INPUTS

TRAINEE_NEURONS = 250
TRAINEE_OUTPUTS = 2
LSG_NEURONS = 800
LSG_ADAPTIVE = 240
TRAINEE_GROUP = NeuronGroup(TRAINEE_NEURONS, v_th=0.6)
LSG_GROUP = NeuronGroup(LSG_NEURONS, v_th=1.3, n_adaptive=LSG_ADAPTIVE)
KAPPA = decay(READOUT_TAU_MS)
"""Decay of both leaky readouts."""
ReadoutInit = Literal["normal", "glorot_uniform"]
"""The LSG readout's initialisation: N(0, 1/n), or Glorot-uniform as in the authors' code."""


def _gaussian(generator: torch.Generator, *shape: int, scale: float) -> torch.Tensor:
    return torch.randn(*shape, generator=generator) * scale


class Trainee(nn.Module):
    """The network that learns a new trajectory from one e-prop update."""

    def __init__(
        self, generator: torch.Generator | None = None, neurons: int = TRAINEE_NEURONS
    ) -> None:
        super().__init__()
        g = generator or torch.Generator().manual_seed(0)
        self.group = NeuronGroup(neurons, v_th=TRAINEE_GROUP.v_th)
        self.synapses = nn.Linear(CLOCK_NEURONS + neurons, neurons, bias=False)
        w_in = _gaussian(g, CLOCK_NEURONS, neurons, scale=1 / math.sqrt(CLOCK_NEURONS))
        w_rec = no_autapses(_gaussian(g, neurons, neurons, scale=1 / math.sqrt(neurons)))
        with torch.no_grad():
            self.synapses.weight.copy_(torch.cat([w_in, w_rec]).T)
        self.readout = nn.Parameter(
            _gaussian(g, neurons, TRAINEE_OUTPUTS, scale=(1 - KAPPA) / math.sqrt(neurons))
        )

    def forward(self, u: torch.Tensor) -> torch.Tensor:
        """Synaptic currents I_t (B, n) of one step for u_t = [x_t, z_{t−1}] (B, 5 + n)."""
        return self.synapses(u)

    def theta(self) -> torch.Tensor:
        """θ = [θ_in; θ_rec] (5 + n, n) in (presynaptic, postsynaptic) layout, no autapses."""
        w = self.synapses.weight.T
        return torch.cat([w[:CLOCK_NEURONS], no_autapses(w[CLOCK_NEURONS:])])

    def velocities(self, z: torch.Tensor) -> torch.Tensor:
        """The leaky readout (B, T, 2) of spikes (B, T, n)."""
        return leaky_filter((z.transpose(0, 1) @ self.readout).transpose(0, 1), KAPPA)


class LearningSignalGenerator(nn.Module):
    """Turns the visible target into one learning signal per trainee neuron."""

    def __init__(
        self,
        generator: torch.Generator | None = None,
        signals: int = TRAINEE_NEURONS,
        group: NeuronGroup = LSG_GROUP,
        readout_init: ReadoutInit = "normal",
    ) -> None:
        super().__init__()
        g = generator or torch.Generator().manual_seed(1)
        n = group.n
        self.group = group
        self.w_in = nn.Parameter(_gaussian(g, LSG_INPUTS, n, scale=1 / math.sqrt(LSG_INPUTS)))
        self.w_rec = nn.Parameter(no_autapses(_gaussian(g, n, n, scale=1 / math.sqrt(n))))
        if (
            readout_init == "glorot_uniform"
        ):  # the authors' Keras default: U(±√(6 / (fan_in + fan_out)))
            limit = math.sqrt(6 / (n + signals))
            w_out = (torch.rand(n, signals, generator=g) * 2 - 1) * limit
        else:
            w_out = _gaussian(g, n, signals, scale=1 / math.sqrt(n))
        self.w_out = nn.Parameter(w_out)

    def forward(
        self, lsg_input: torch.Tensor, *, bf16_backward: bool = False
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Learning signals L (B, T, 250) and the LSG's spikes (B, T, 800) for inputs (B, T, 53);
        ``bf16_backward``: see :func:`~l2l.eprop.recurrent.spiking_run`."""
        # time-major products: the spiking run keeps (T, B, n) storage and hands out (B, T, n) views
        current = (lsg_input.transpose(0, 1) @ self.w_in).transpose(0, 1)
        run = spiking_run(current, no_autapses(self.w_rec), self.group, bf16_backward=bf16_backward)
        return leaky_filter(spike_readout(run, self.w_out), KAPPA), run.z
