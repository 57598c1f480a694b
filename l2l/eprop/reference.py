"""The straightforward implementation of an episode: one plain time loop, autograd everywhere.

Inputs are indexed per step (``x[:, t]``), projections are computed inside the loop, the
eligibility traces e_ji^t = ψ_j^t ū_i^t are formed at every step and summed with the learning
signals, and readouts are updated per step. It defines what :func:`run_episode` must compute
(tests compare losses and gradients) and is the baseline of ``benchmarks/bench_eprop.py``.
"""

from __future__ import annotations

import torch

from l2l.eprop.eligibility import ETA
from l2l.eprop.natural_eprop import Episode, apply_update
from l2l.eprop.networks import KAPPA, LearningSignalGenerator, Trainee
from l2l.eprop.neurons import initial_state, neuron_step, no_autapses
from l2l.eprop.recurrent import Run
from l2l.eprop.task import TaskBatch, clock


def straightforward_episode(
    trainee: Trainee, lsg: LearningSignalGenerator, tasks: TaskBatch
) -> Episode:
    batch, steps = tasks.omega.shape[:2]
    x = clock(steps).to(tasks.omega).expand(batch, -1, -1)

    # learning-signal generator
    group = lsg.group
    state = initial_state(group, batch, x)
    adaptive = group.adaptive_mask(x)
    w_rec = no_autapses(lsg.w_rec)
    signal = x.new_zeros(batch, lsg.w_out.shape[1])
    signals, lsg_z = [], []
    for t in range(steps):
        current = tasks.lsg_input[:, t] @ lsg.w_in + state.z @ w_rec
        state, _ = neuron_step(group, state, current, adaptive)
        signal = KAPPA * signal + state.z @ lsg.w_out
        signals.append(signal)
        lsg_z.append(state.z)

    # trainee, first run, with eligibility traces
    group = trainee.group
    theta = trainee.theta()
    state = initial_state(group, batch, x)
    trace = x.new_zeros(batch, theta.shape[0])
    total = x.new_zeros(batch, *theta.shape)
    z1, psi1 = [], []
    for t in range(steps):
        u = torch.cat([x[:, t], state.z], -1)
        state, psi = neuron_step(group, state, u @ theta)
        trace = group.alpha * trace + u
        eligibility = trace.unsqueeze(2) * psi.unsqueeze(1)
        total = total + eligibility * signals[t].unsqueeze(1)
        z1.append(state.z)
        psi1.append(psi)
    theta1 = apply_update(theta, -ETA * total)

    # trainee, second run, with its own θ¹ per trajectory
    state = initial_state(group, batch, x)
    omega = x.new_zeros(batch, trainee.readout.shape[1])
    z2, omegas = [], []
    for t in range(steps):
        u = torch.cat([x[:, t], state.z], -1)
        state, _ = neuron_step(group, state, torch.einsum("bi,bij->bj", u, theta1))
        omega = KAPPA * omega + state.z @ trainee.readout
        z2.append(state.z)
        omegas.append(omega)

    def stack(xs):
        return torch.stack(xs, 1)

    return Episode(
        stack(signals),
        stack(lsg_z),
        Run(stack(z1), stack(psi1)),
        theta,
        theta1,
        Run(stack(z2), stack(z2)),
        stack(omegas),
    )
