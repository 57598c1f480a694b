"""ED-Scorbot forward kinematics (SPEC §4a): the end effector's position from its joint angles.

The study's D–H table does not reproduce the authors' own kinematics (its d₂ has the wrong sign
and the expanded equations contain typos), so we use what their code computes: the standard
D–H product ``T = Π_i Rz(θ_i) Tz(d_i) Tx(a_i) Rx(α_i)`` with the constants below and
``θ = (−q₁, −q₂, −q₃, q₄)``, the joint variables ``q`` starting at 0. Only the base (q₁) and
shoulder (q₂) move in the task; q₃ = q₄ = 0. Everything is differentiable so the meta-training
loss can go through it.
"""

from __future__ import annotations

import functools
import math

import torch

DH_ALPHA_RAD = (-math.pi / 2, 0.0, 0.0, 0.0)
DH_D_M = (0.3585, -0.098, 0.065, 0.0)
DH_A_M = (0.05, 0.30, 0.35, 0.22)
JOINT_SIGNS = (-1.0, -1.0, -1.0, 1.0)
"""θ_i = sign_i · q_i: how the joint variables enter the D–H table."""

JOINT_LIMITS_RAD = (math.radians(130.0), math.radians(70.0))
"""Safe range |q| of the moving joints, base and shoulder (SPEC §4a)."""


def _dh(theta: torch.Tensor, d: float, a: float, alpha: float) -> torch.Tensor:
    """The (…, 4, 4) homogeneous transform of one D–H link."""
    ct, st = torch.cos(theta), torch.sin(theta)
    ca, sa = math.cos(alpha), math.sin(alpha)
    zero, one = torch.zeros_like(theta), torch.ones_like(theta)
    rows = [
        [ct, -st * ca, st * sa, a * ct],
        [st, ct * ca, -ct * sa, a * st],
        [zero, zero + sa, zero + ca, zero + d],
        [zero, zero, zero, one],
    ]
    return torch.stack([torch.stack(r, dim=-1) for r in rows], dim=-2)


def forward_kinematics(q: torch.Tensor) -> torch.Tensor:
    """End-effector position (…, 3) in metres for joint angles ``q`` (…, k), k ≤ 4, in radians.

    Joints beyond the k given stay at 0. At q = 0 the tip is at (0.92, −0.033, 0.3585) m.
    """
    if q.shape[-1] > 4:
        raise ValueError(f"the arm has 4 joints in its D–H table; got {q.shape[-1]} angles")
    pad = q.new_zeros(*q.shape[:-1], 4 - q.shape[-1])
    q = torch.cat([q, pad], dim=-1)
    transform = None
    for i in range(4):
        link = _dh(JOINT_SIGNS[i] * q[..., i], DH_D_M[i], DH_A_M[i], DH_ALPHA_RAD[i])
        transform = link if transform is None else transform @ link
    return transform[..., :3, 3]


def clamp_to_limits(q: torch.Tensor) -> torch.Tensor:
    """Base and shoulder angles (…, 2) clipped to the safe range."""
    limits = q.new_tensor(JOINT_LIMITS_RAD)
    return torch.maximum(torch.minimum(q, limits), -limits)


def within_limits(q: torch.Tensor) -> torch.Tensor:
    """Whether every step of each trajectory (…, T, 2) stays within the joint limits (…)."""
    return (q.abs() <= q.new_tensor(JOINT_LIMITS_RAD)).all(dim=-1).all(dim=-1)


@functools.lru_cache(maxsize=4)
def workspace_bounds(points: int = 181) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower and upper corners (3,) of the box the tip reaches with base and shoulder in range."""
    q1 = torch.linspace(-JOINT_LIMITS_RAD[0], JOINT_LIMITS_RAD[0], points, dtype=torch.float64)
    q2 = torch.linspace(-JOINT_LIMITS_RAD[1], JOINT_LIMITS_RAD[1], points, dtype=torch.float64)
    grid = torch.stack(torch.meshgrid(q1, q2, indexing="ij"), dim=-1).reshape(-1, 2)
    xyz = forward_kinematics(grid)
    return xyz.min(dim=0).values.float(), xyz.max(
        dim=0
    ).values.float()  # cached: treat as read-only


INTEGRATION_STEP = 0.01
"""Angular velocities are integrated to angles with this step per 1 ms network step — the
authors' code's factor (SPEC §4a), which produced the published numbers."""


def integrate_velocity(
    omega: torch.Tensor, step: float = INTEGRATION_STEP, *, clamp: bool = True
) -> torch.Tensor:
    """Joint angles (…, T, 2) from angular velocities (…, T, 2), starting at 0, clipped to the
    limits unless ``clamp=False`` (the authors' loss does not clip)."""
    angles = step * torch.cumsum(omega, dim=-2)
    return clamp_to_limits(angles) if clamp else angles
