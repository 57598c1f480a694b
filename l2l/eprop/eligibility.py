"""Leaky traces over time and natural e-prop's one-shot weight update (SPEC §4a).

Both the leaky readouts (out_t = κ out_{t−1} + y_t) and the eligibility traces
(ū_t = α ū_{t−1} + u_t) are the same first-order filter along time; :func:`leaky_filter` runs it
with a hand-written backward (the adjoint is the same filter run backwards in time), so a
250-step filter adds two autograd nodes instead of 500.

The update of the trainee's input and recurrent weights is one batched matmul over time,

    Δθ = −η Σ_t ū_tᵀ (ψ_t ⊙ L_t),    u_t = [x_t, z_{t−1}] (input spikes and last step's spikes),

instead of a per-step outer product of eligibility traces e_ji^t = ψ_j^t ū_i^t.
"""

from __future__ import annotations

import torch

ETA = 1e-4
"""Inner-loop learning rate η."""


class _LeakyFilter(torch.autograd.Function):
    @staticmethod
    def forward(ctx, x: torch.Tensor, decay: float, reverse: bool) -> torch.Tensor:
        ctx.decay, ctx.reverse = decay, reverse
        return _scan(x, decay, reverse)

    @staticmethod
    def backward(ctx, grad: torch.Tensor):
        return _scan(grad, ctx.decay, not ctx.reverse), None, None


def _scan(x: torch.Tensor, decay: float, reverse: bool) -> torch.Tensor:
    """The filter over dim 1, run on time-major storage so that each step is one contiguous add."""
    xt = x.transpose(0, 1).contiguous()
    out = torch.empty_like(xt)
    steps = range(xt.shape[0] - 1, -1, -1) if reverse else range(xt.shape[0])
    acc = None
    for t in steps:
        acc = out[t].copy_(xt[t]) if acc is None else torch.add(xt[t], acc, alpha=decay, out=out[t])
    return out.transpose(0, 1)


def leaky_filter(x: torch.Tensor, decay: float, *, reverse: bool = False) -> torch.Tensor:
    """y_t = decay·y_{t−1} + x_t along dim 1 of ``x`` (batch, T, …), y_{−1} = 0.

    The result is a view of time-major storage; ``x`` may be one too (then nothing is copied).
    """
    return _LeakyFilter.apply(x, float(decay), reverse)


def weight_change(
    u: torch.Tensor,
    psi: torch.Tensor,
    learning_signal: torch.Tensor,
    alpha: float,
    eta: float = ETA,
) -> torch.Tensor:
    """Δθ (batch, n_in + n, n) = −η Σ_t ū_tᵀ (ψ_t ⊙ L_t) from u (B, T, n_in + n), ψ and L
    (B, T, n); u and ψ may have batch 1 (one run shared by every trajectory)."""
    traces = leaky_filter(u, alpha)
    return -eta * torch.matmul(traces.transpose(1, 2), psi * learning_signal)
