"""Running a recurrent population of spiking neurons through time.

Two ways, one set of equations (:mod:`l2l.eprop.neurons`):

* :func:`simulate` — a step loop through :func:`neuron_step` whose synaptic current comes from a
  callable: the trainee on hardware (the callable is the deployed MVM layer) and the plain
  reference.
* :func:`spiking_run` — every run in meta-training (LSG, the trainee's two runs) as one autograd
  node with a hand-written backward (BPTT's adjoint recursion), for a shared recurrent matrix or
  one per trajectory (after the one-shot update). It returns the spikes and e-prop's ψ, and
  propagates gradients into both (ψ depends on v, which the meta-gradient must see), plus the
  spikes' indices for sparse products (:func:`spike_readout`).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from typing import NamedTuple

import torch

from l2l.eprop.neurons import DAMPENING, NeuronGroup, initial_state, neuron_step


class Run(NamedTuple):
    z: torch.Tensor  # (B, T, n) spikes
    psi: torch.Tensor  # (B, T, n) pseudo-derivatives
    spikes: torch.Tensor | None = None  # (2, nnz) [t·B + b, neuron] of z's ones (from spiking_run)


def simulate(
    group: NeuronGroup,
    drive: Sequence[torch.Tensor],
    current: Callable[[torch.Tensor, torch.Tensor], torch.Tensor],
) -> Run:
    """Run ``group`` for ``len(drive)`` steps; step t's current is
    ``current(drive[t], z_{t−1})``."""
    state = initial_state(group, drive[0].shape[0], drive[0])
    adaptive = group.adaptive_mask(drive[0]) if group.n_adaptive else None
    zs, psis = [], []
    for d in drive:
        state, psi = neuron_step(group, state, current(d, state.z), adaptive)
        zs.append(state.z)
        psis.append(psi)
    return Run(torch.stack(zs, 1), torch.stack(psis, 1))


def _recurrent(out: torch.Tensor, b: torch.Tensor, i: torch.Tensor, w: torch.Tensor) -> None:
    """``out`` += z w for the spikes z (B, n) at (trajectory b, neuron i) and a shared (n, n) or
    per-trajectory (B, n, n) contiguous w.

    Spikes are sparse (10–20 Hz: 1–2 % of entries), so the rows of w of the neurons that spiked
    are gathered and summed instead of a dense product: the same sum in another order.
    """
    rows = (
        w.index_select(0, i)
        if w.dim() == 2
        else w.flatten(0, 1).index_select(0, b * w.shape[1] + i)
    )
    out.index_add_(0, b, rows)


def _spike_matrix(
    index: torch.Tensor, shape: tuple[int, int], like: torch.Tensor, coalesced: bool
) -> torch.Tensor:
    """A sparse COO matrix of ones at ``index`` (2, nnz), built from nonzero() (valid by
    construction)."""
    return torch.sparse_coo_tensor(
        index, like.new_ones(index.shape[1]), shape, check_invariants=False, is_coalesced=coalesced
    )


TRAJECTORIES_PER_CHUNK = 16
"""Trajectories whose own recurrent weights (250 × 250 for the trainee's second run, 250 KB each)
the backward pass takes through all steps together: they fit in cache, a batch of 90 does not
(``benchmarks/bench_eprop.py`` times the whole iteration)."""


class _SpikingRun(torch.autograd.Function):
    """Forward: the neuron equations for all T steps. Backward, with
    q_t = ∂L/∂z_t·ψ_t + ∂L/∂ψ_t·ψ'_t:

        δv_t = q_t + α δv_{t+1}
        δb_t = −β (q_t + z_{t−1} δv_t) + ρ δb_{t+1}                   (ALIF neurons; without
                                                                       q_t if the group stops
                                                                       the threshold's gradient)
        ∂L/∂z_t = g_t + δv_{t+1} W_recᵀ − A_{t+1} δv_{t+1} + δb_{t+1}  (g_t: from outside)

    and ∂L/∂I_t = δv_t, ∂L/∂W_rec = Σ_t z_{t−1}ᵀ δv_t as one sparse × dense product.

    All per-step state lives in preallocated time-major (T, B, n) buffers that the step's ops
    write into (``out=``/in place), so a step is a handful of kernels and no allocations;
    ψ and ψ' are computed for all steps at once after the loop.
    """

    @staticmethod
    def forward(ctx, current, w_rec, group: NeuronGroup, bf16_backward: bool):
        ctx.set_materialize_grads(False)
        cur = current.transpose(0, 1).contiguous()  # (T, B, n)
        w_rec = w_rec.contiguous()  # flattened per step for the row gather
        steps, batch, n = cur.shape
        alpha, v_th, beta, n_ref = group.alpha, group.v_th, group.beta, group.refractory_steps
        ada = slice(n - group.n_adaptive, n)
        zs = torch.empty_like(cur)
        v_minus_a = torch.empty_like(
            cur
        )  # v_t − A_t + v_th: the spike condition is v_minus_a > v_th
        active = torch.empty_like(cur)  # 1.0 where not refractory (float: bool kernels are slower)
        bs = cur.new_empty(steps, batch, group.n_adaptive) if group.n_adaptive else None
        v = cur.new_zeros(batch, n)
        z = cur.new_zeros(batch, n)
        r = cur.new_zeros(batch, n)
        b = cur.new_zeros(batch, group.n_adaptive) if bs is not None else None
        spike_index = []  # (trajectory, neuron) of each step's spikes
        for t in range(steps):
            if bs is None:  # LIF: v is v_minus_a
                v = torch.add(cur[t], v, alpha=alpha, out=v_minus_a[t])
            else:
                v.mul_(alpha).add_(cur[t])
            if t > 0:
                _recurrent(v, *spike_index[-1], w_rec)
            v.sub_(z, alpha=v_th)
            if bs is not None:
                b = torch.add(z[:, ada], b, alpha=group.rho, out=bs[t])
                v[:, ada].addcmul_(z[:, ada], b, value=-beta)
                v_minus_a[t] = v
                v_minus_a[t, :, ada].sub_(b, alpha=beta)
            torch.le(r, 0.0, out=active[t])
            z = torch.gt(v_minus_a[t], v_th, out=zs[t]).mul_(active[t])
            r.add_(z, alpha=n_ref).sub_(1.0).clamp_(0.0, n_ref)
            spike_index.append(z.nonzero(as_tuple=True))
        psi = (v_minus_a - v_th).div_(v_th).abs_().neg_().add_(1.0).clamp_(min=0.0)
        psi.mul_(DAMPENING / v_th).mul_(active)
        step = torch.cat([torch.full_like(traj, k) for k, (traj, _) in enumerate(spike_index)])
        spikes = torch.stack(
            [
                step * batch + torch.cat([traj for traj, _ in spike_index]),
                torch.cat([neuron for _, neuron in spike_index]),
            ]
        )
        ctx.mark_non_differentiable(spikes)
        ctx.group, ctx.bf16_backward = group, bf16_backward
        ctx.save_for_backward(w_rec, zs, v_minus_a, active, bs, psi, spikes)
        return zs.transpose(0, 1), psi.transpose(0, 1), spikes

    @staticmethod
    def backward(ctx, grad_z, grad_psi, _):
        w_rec, zs, v_minus_a, active, bs, psi, spikes = ctx.saved_tensors
        group = ctx.group
        alpha, v_th, beta, rho = group.alpha, group.v_th, group.beta, group.rho
        steps, batch, n = zs.shape
        ada = slice(n - group.n_adaptive, n)
        shared = w_rec.dim() == 2
        w_t = w_rec.transpose(-1, -2)
        if not shared:  # bmm would copy a transposed batch of matrices at every step
            w_t = w_t.contiguous()
        elif ctx.bf16_backward:
            w_t = w_t.to(torch.bfloat16)
        grad_z = grad_z.transpose(0, 1) if grad_z is not None else None
        slope_term = None  # ∂L/∂ψ_t·ψ'_t with ψ' = −λ/v_th² sign(v_scaled) inside the triangle
        if grad_psi is not None:
            v_scaled = (v_minus_a - v_th).div_(v_th)
            inside = (v_scaled.abs() < 1.0).to(active.dtype).mul_(active)
            slope_term = grad_psi.transpose(0, 1) * v_scaled.sign_().mul_(inside).mul_(
                -DAMPENING / v_th**2
            )
        grad_current = torch.empty_like(zs)
        # Per-trajectory weights go through the steps a chunk of trajectories at a time, so the
        # chunk's matrices stay in cache across the steps (the whole batch's do not fit).
        chunk = batch if shared else TRAJECTORIES_PER_CHUNK
        for start in range(0, batch, chunk):
            rows = slice(start, min(start + chunk, batch))
            w_rows = w_t if shared else w_t[rows]
            delta = delta_b = None  # dL/dv_{t+1}, dL/db_{t+1}
            for t in range(steps - 1, -1, -1):
                if delta is None:
                    g = (
                        grad_z[t, rows].clone(memory_format=torch.contiguous_format)
                        if grad_z is not None
                        else zs.new_zeros(rows.stop - rows.start, n)
                    )
                else:
                    if shared and ctx.bf16_backward:
                        g = torch.mm(delta.to(w_rows.dtype), w_rows).to(delta.dtype)
                        if grad_z is not None:
                            g.add_(grad_z[t, rows])
                    elif shared:
                        g = (
                            torch.mm(delta, w_rows)
                            if grad_z is None
                            else torch.addmm(grad_z[t, rows], delta, w_rows)
                        )
                    else:
                        g = torch.bmm(delta.unsqueeze(1), w_rows).squeeze(1)
                        if grad_z is not None:
                            g.add_(grad_z[t, rows])
                    g.sub_(delta, alpha=v_th)
                    if delta_b is not None:
                        g[:, ada].addcmul_(bs[t + 1, rows], delta[:, ada], value=-beta).add_(
                            delta_b
                        )
                q = g.mul_(psi[t, rows])
                if slope_term is not None:
                    q.add_(slope_term[t, rows])
                delta = (
                    grad_current[t, rows].copy_(q)
                    if delta is None
                    else torch.add(q, delta, alpha=alpha, out=grad_current[t, rows])
                )
                if bs is not None:
                    # ∂L/∂b_t: through the spike's threshold (q_t, unless stopped) and the reset
                    # z_{t−1}·A_t
                    new_b = (
                        q[:, ada].clone()
                        if group.threshold_gradient
                        else torch.zeros_like(q[:, ada])
                    )
                    if t > 0:
                        new_b.addcmul_(zs[t - 1, rows, ada], delta[:, ada])
                    new_b.mul_(-beta)
                    delta_b = new_b if delta_b is None else new_b.add_(delta_b, alpha=rho)
        grad_w = None
        if ctx.needs_input_grad[1]:
            grad_w = _spike_outer_sum(spikes, grad_current[1:], w_rec.shape)
        return grad_current.transpose(0, 1), grad_w, None, None


def _spike_outer_sum(spikes: torch.Tensor, later: torch.Tensor, shape: torch.Size) -> torch.Tensor:
    """Σ_t z_{t−1}ᵀ δ_t (summed over trajectories for a shared ``shape`` (n, n), per trajectory
    for (B, n, n)) as one sparse × dense product, from the spikes and δ_{1…T−1} (T − 1, B, n).

    Spikes are 1–2 % of z, so this skips the ~99 % zero terms of the dense (n × TB)(TB × n).
    """
    steps, batch, n = later.shape
    rows, i = spikes[:, spikes[0] < steps * batch]  # z_0 … z_{T−2}: row t·B + b meets δ_{t+1}
    out_rows = i if len(shape) == 2 else rows % batch * n + i
    prev = _spike_matrix(
        torch.stack([out_rows, rows]), (math.prod(shape[:-1]), steps * batch), later, False
    )
    return torch.sparse.mm(prev, later.flatten(0, 1)).view(shape)


class _SpikeReadout(torch.autograd.Function):
    """z W for spikes z (B, T, n) given as indices: sparse forward and ∂L/∂W, dense ∂L/∂z."""

    @staticmethod
    def forward(ctx, z, spikes, w):
        batch, steps, n = z.shape
        matrix = _spike_matrix(spikes, (steps * batch, n), w, True)
        ctx.save_for_backward(matrix, w)
        ctx.shape = (steps, batch, n)
        return torch.sparse.mm(matrix, w).view(steps, batch, -1).transpose(0, 1)

    @staticmethod
    def backward(ctx, grad):
        matrix, w = ctx.saved_tensors
        steps, batch, n = ctx.shape
        grad = grad.transpose(0, 1).reshape(steps * batch, -1)
        grad_z = (
            (grad @ w.T).view(steps, batch, n).transpose(0, 1) if ctx.needs_input_grad[0] else None
        )
        grad_w = torch.sparse.mm(matrix.t(), grad) if ctx.needs_input_grad[2] else None
        return grad_z, None, grad_w


def spike_readout(run: Run, w: torch.Tensor) -> torch.Tensor:
    """``run.z @ w`` (B, T, m) for a run of :func:`spiking_run`, using the spikes' sparsity;
    the result is a view of time-major storage."""
    return _SpikeReadout.apply(run.z, run.spikes, w)


def spiking_run(
    current: torch.Tensor, w_rec: torch.Tensor, group: NeuronGroup, *, bf16_backward: bool = False
) -> Run:
    """A LIF/ALIF population driven by ``current`` (B, T, n) with recurrent weights ``w_rec``
    ((n, n) shared, or (B, n, n) per trajectory; diagonal already zero), as one autograd node.

    ``z`` and ``psi`` are (B, T, n) views of time-major storage: a time-major caller gets
    contiguous (T, B, n) tensors back with ``.transpose(0, 1)``, and may pass ``current`` that way.

    ``bf16_backward`` (shared ``w_rec`` only; off by default): the backward's per-step product
    δv_{t+1} W_recᵀ takes bfloat16 operands and result (8-bit mantissa; ~5× faster where the
    CPU has AMX). The forward — spikes, ψ, the loss — is unchanged; the gradients of the weights
    before this run differ by ≈ 0.04 % (relative norm, full model at batch 90; tested to < 1 %
    in ``tests/l2l/test_eprop_gradients.py``), so it is an explicit choice, not exact.
    """
    return Run(*_SpikingRun.apply(current, w_rec, group, bf16_backward))
