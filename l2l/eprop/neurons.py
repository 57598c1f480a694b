"""LIF and ALIF spiking neurons in discrete time (δt = 1 ms), as in SPEC §4a.

    b_t = ρ b_{t−1} + z_{t−1}                     (ALIF only; A_t = v_th + β b_t, LIF: A_t = v_th)
    v_t = α v_{t−1} + I_t − z_{t−1} A_t            (soft reset; I_t = W_in x_t + W_rec z_{t−1})
    z_t = H((v_t − A_t)/v_th)  unless refractory   (refractory while r_{t−1} > 0)
    r_t = clip(r_{t−1} + n_ref z_t − 1, 0, n_ref)

with α = e^{−δt/τ_m}, ρ = e^{−δt/τ_a}. Gradients of the spike use the pseudo-derivative
ψ_t = λ·max(0, 1 − |(v_t − A_t)/v_th|)/v_th (zero while refractory), which is also the
postsynaptic factor of e-prop's eligibility traces. A group with ``threshold_gradient=False``
treats the adaptive threshold A_t as a constant inside the spike function, as the authors' code
does (their custom gradient returns None for it); the reset term −z_{t−1} A_t keeps its gradient.
The recurrent weights' diagonal is held at 0 (no autapses) by whoever owns the weights
(:func:`no_autapses`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import NamedTuple

import torch

TAU_M_MS = 20.0
TAU_A_MS = 600.0
REFRACTORY_STEPS = 5
DAMPENING = 0.3
ADAPTATION_BETA = 1.6
READOUT_TAU_MS = 20.0
DT_MS = 1.0


def decay(tau_ms: float) -> float:
    """The per-step decay e^{−δt/τ}."""
    return math.exp(-DT_MS / tau_ms)


class SpikeFunction(torch.autograd.Function):
    """Heaviside forward, dampened triangular pseudo-derivative λ·max(0, 1 − |x|) backward."""

    @staticmethod
    def forward(ctx, v_scaled: torch.Tensor) -> torch.Tensor:
        ctx.save_for_backward(v_scaled)
        return (v_scaled > 0).to(v_scaled.dtype)

    @staticmethod
    def backward(ctx, grad: torch.Tensor) -> torch.Tensor:
        (v_scaled,) = ctx.saved_tensors
        return grad * DAMPENING * torch.clamp(1.0 - v_scaled.abs(), min=0.0)


spike = SpikeFunction.apply


def pseudo_derivative(
    v_scaled: torch.Tensor, v_th: float, refractory: torch.Tensor
) -> torch.Tensor:
    """ψ = dz/dv as e-prop uses it: λ·max(0, 1 − |v_scaled|)/v_th, zero while refractory."""
    psi = DAMPENING * torch.clamp(1.0 - v_scaled.abs(), min=0.0) / v_th
    return psi.masked_fill(refractory, 0.0)


def no_autapses(w_rec: torch.Tensor) -> torch.Tensor:
    """``w_rec`` (…, n, n) with its diagonal zeroed, differentiably."""
    n = w_rec.shape[-1]
    return w_rec * (1.0 - torch.eye(n, dtype=w_rec.dtype, device=w_rec.device))


@dataclass(frozen=True)
class NeuronGroup:
    """A population of ``n`` neurons whose last ``n_adaptive`` are ALIF."""

    n: int
    v_th: float
    n_adaptive: int = 0
    tau_m_ms: float = TAU_M_MS
    tau_a_ms: float = TAU_A_MS
    beta: float = ADAPTATION_BETA
    refractory_steps: int = REFRACTORY_STEPS
    threshold_gradient: bool = True
    """Whether the spike's gradient reaches the ALIF threshold A_t (False: the authors' code)."""

    @property
    def alpha(self) -> float:
        return decay(self.tau_m_ms)

    @property
    def rho(self) -> float:
        return decay(self.tau_a_ms)

    def adaptive_mask(self, like: torch.Tensor) -> torch.Tensor:
        mask = torch.zeros(self.n, dtype=like.dtype, device=like.device)
        mask[self.n - self.n_adaptive :] = 1.0
        return mask


class NeuronState(NamedTuple):
    v: torch.Tensor  # membrane potential (batch, n)
    z: torch.Tensor  # spikes of the last step
    r: torch.Tensor  # refractory counter (no gradient)
    b: torch.Tensor | None  # adaptation (ALIF); None for an all-LIF group


def initial_state(group: NeuronGroup, batch: int, like: torch.Tensor) -> NeuronState:
    zeros = like.new_zeros(batch, group.n)
    return NeuronState(zeros, zeros, zeros, zeros if group.n_adaptive else None)


def neuron_step(
    group: NeuronGroup,
    state: NeuronState,
    current: torch.Tensor,
    adaptive: torch.Tensor | None = None,
) -> tuple[NeuronState, torch.Tensor]:
    """One 1 ms step given the synaptic current I_t; returns the new state and ψ_t.

    ``adaptive`` is ``group.adaptive_mask`` (pass it in to build it once per run).
    """
    threshold: torch.Tensor | float = group.v_th
    b = state.b
    if b is not None:
        b = group.rho * b + state.z
        threshold = group.v_th + group.beta * b * adaptive
    v = group.alpha * state.v + current - state.z * threshold
    spike_threshold = threshold
    if not group.threshold_gradient and isinstance(threshold, torch.Tensor):
        spike_threshold = threshold.detach()
    v_scaled = (v - spike_threshold) / group.v_th
    refractory = state.r > 0
    z = spike(v_scaled).masked_fill(refractory, 0.0)
    r = torch.clamp(
        state.r + group.refractory_steps * z.detach() - 1.0, 0.0, group.refractory_steps
    )
    return NeuronState(v, z, r, b), pseudo_derivative(v_scaled, group.v_th, refractory)
