"""One natural e-prop episode and the meta-training loss (SPEC §4, §4a).

An episode: the LSG sees the target and emits learning signals L; the trainee runs 250 ms on the
clock with its meta-learned weights θ; its input and recurrent weights take one e-prop step
θ¹ = θ − η Σ_t L^t ⊙ e^t (one θ¹ per trajectory); the trainee runs 250 ms more with θ¹ and must
now produce the target. Everything is differentiable, so BPTT reaches θ, the readout and the
LSG through both runs and the update.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from l2l.eprop.eligibility import weight_change
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.recurrent import Run, spiking_run
from l2l.eprop.task import CLOCK_NEURONS, TaskBatch, clock
from l2l.robot import forward_kinematics, integrate_velocity

LOSS_VELOCITY_WEIGHT = 0.5
LOSS_POSITION_WEIGHT = 0.5
RATE_REGULARISATION = 0.25
TRAINEE_RATE_HZ = 20.0
LSG_RATE_HZ = 10.0


@dataclass
class Episode:
    learning_signal: torch.Tensor  # (B, T, n)
    lsg_spikes: torch.Tensor  # (B, T, 800)
    first: Run  # the trainee before the update
    theta: torch.Tensor  # (5 + n, n) θ
    theta_updated: torch.Tensor  # (B, 5 + n, n) θ¹
    second: Run  # the trainee after the update
    omega: torch.Tensor  # (B, T, 2) velocities after the update


def presynaptic(x: torch.Tensor, z: torch.Tensor) -> torch.Tensor:
    """u_t = [x_t, z_{t−1}] (B, T, 5 + n): what the trainee's synapses see at each step."""
    z = z.transpose(0, 1)  # built time-major, as the trace filter and the spiking run store it
    z_prev = torch.cat([z.new_zeros(1, *z.shape[1:]), z[:-1]])
    return torch.cat([x.unsqueeze(1).expand(-1, z.shape[1], -1), z_prev], -1).transpose(0, 1)


def apply_update(theta: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """θ¹ = θ + Δθ with the recurrent diagonal held at 0 (broadcast over trajectories)."""
    keep = torch.ones_like(theta)
    keep[CLOCK_NEURONS:].fill_diagonal_(0.0)
    return theta + delta * keep


def run_episode(
    trainee: Trainee, lsg: LearningSignalGenerator, tasks: TaskBatch, *, bf16_backward: bool = False
) -> Episode:
    """One episode; ``bf16_backward`` runs the LSG's backward recurrence in bfloat16 (forward and
    loss unchanged, LSG input/recurrent gradients ≈ 0.04 % off; see
    :func:`~l2l.eprop.recurrent.spiking_run`)."""
    steps = tasks.omega.shape[1]
    x = clock(steps).to(tasks.omega)
    group = trainee.group
    theta = trainee.theta()
    learning_signal, lsg_spikes = lsg(tasks.lsg_input, bf16_backward=bf16_backward)
    # The first run sees only the clock through the shared θ, so it is the same for every
    # trajectory: it runs once, and the gradients of all trajectories meet in its expansion.
    shared = spiking_run((x @ theta[:CLOCK_NEURONS]).unsqueeze(0), theta[CLOCK_NEURONS:], group)
    delta = weight_change(presynaptic(x, shared.z), shared.psi, learning_signal, group.alpha)
    theta1 = apply_update(theta, delta)
    second = spiking_run(x @ theta1[:, :CLOCK_NEURONS], theta1[:, CLOCK_NEURONS:], group)
    batch = len(tasks)
    first = Run(shared.z.expand(batch, -1, -1), shared.psi.expand(batch, -1, -1))
    return Episode(
        learning_signal, lsg_spikes, first, theta, theta1, second, trainee.velocities(second.z)
    )


def rate_penalty(z: torch.Tensor, rate_hz: float) -> torch.Tensor:
    """ε Σ_j (mean_{batch,t} z_j − f·δt)² for spikes (…, n)."""
    rate = z.flatten(0, -2).mean(0)
    return RATE_REGULARISATION * ((rate - rate_hz * 1e-3) ** 2).sum()


def meta_loss(
    episode: Episode, tasks: TaskBatch, *, clamp_angles: bool = True
) -> tuple[torch.Tensor, dict[str, float]]:
    """0.5·MSE(ω) + 0.5·MSE(xyz) + rate terms (trainee over both runs, LSG), and metrics;
    ``clamp_angles=False`` integrates the predicted velocities without the joint limits."""
    omega = episode.omega
    position = forward_kinematics(integrate_velocity(omega, clamp=clamp_angles))
    mse_omega = ((omega - tasks.omega) ** 2).mean()
    mse_position = ((position - tasks.position_m) ** 2).mean()
    trainee_z = torch.cat([episode.first.z, episode.second.z], 1)
    regulariser = rate_penalty(trainee_z, TRAINEE_RATE_HZ) + rate_penalty(
        episode.lsg_spikes, LSG_RATE_HZ
    )
    loss = LOSS_VELOCITY_WEIGHT * mse_omega + LOSS_POSITION_WEIGHT * mse_position + regulariser
    with torch.no_grad():
        rmse_joint = ((omega - tasks.omega) ** 2).mean((0, 1)).sqrt()
        metrics = {
            "loss": float(loss),
            "rmse_base": float(rmse_joint[0]),
            "rmse_shoulder": float(rmse_joint[1]),
            "rmse_cm": float(((position - tasks.position_m) ** 2).sum(-1).mean().sqrt() * 100),
            "rate_trainee_hz": float(trainee_z.mean() * 1e3),
            "rate_lsg_hz": float(episode.lsg_spikes.mean() * 1e3),
        }
    return loss, metrics
