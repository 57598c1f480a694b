import math

import pytest
import torch

from l2l.robot import (
    JOINT_LIMITS_RAD,
    KinematicArm,
    PhysicalArmConfig,
    SimulatedPhysicalArm,
    forward_kinematics,
    integrate_velocity,
    make_robot,
)


def test_tip_at_zero_angles():
    torch.testing.assert_close(
        forward_kinematics(torch.zeros(4)), torch.tensor([0.92, -0.033, 0.3585])
    )


def test_forward_kinematics_matches_closed_forms():
    g = torch.Generator().manual_seed(0)
    q1 = (torch.rand(200, generator=g, dtype=torch.float64) * 2 - 1) * JOINT_LIMITS_RAD[0]
    q2 = (torch.rand(200, generator=g, dtype=torch.float64) * 2 - 1) * JOINT_LIMITS_RAD[1]
    r = 0.05 + 0.87 * torch.cos(q2)
    expected = torch.stack(
        [
            r * torch.cos(q1) - 0.033 * torch.sin(q1),
            -r * torch.sin(q1) - 0.033 * torch.cos(q1),
            0.3585 + 0.87 * torch.sin(q2),
        ],
        -1,
    )
    torch.testing.assert_close(forward_kinematics(torch.stack([q1, q2], -1)), expected)


def test_forward_kinematics_is_differentiable_and_refuses_extra_joints():
    q = torch.tensor([[0.3, -0.2]], requires_grad=True)
    forward_kinematics(q).sum().backward()
    assert torch.isfinite(q.grad).all() and q.grad.abs().sum() > 0
    with pytest.raises(ValueError, match="4 joints"):
        forward_kinematics(torch.zeros(5))


def test_integration_uses_step_and_clips_at_limits():
    omega = torch.full((1, 300, 2), 1.0)
    q = integrate_velocity(omega)
    torch.testing.assert_close(q[0, 0], torch.tensor([0.01, 0.01]))
    assert q[0, -1, 0] == pytest.approx(min(3.0, JOINT_LIMITS_RAD[0]))
    assert q[0, -1, 1] == pytest.approx(JOINT_LIMITS_RAD[1])


def test_kinematic_arm_reaches_commands_instantly():
    omega = torch.randn(2, 50, 2) * 0.3
    traj = KinematicArm().execute(omega)
    torch.testing.assert_close(traj.joint_angles, integrate_velocity(omega))
    torch.testing.assert_close(traj.end_effector_m, forward_kinematics(integrate_velocity(omega)))


def test_physical_arm_settles_on_a_held_command():
    arm = SimulatedPhysicalArm(PhysicalArmConfig(encoder_resolution_rad=0.0))
    step = torch.full((1, 40, 2), 0.5)
    q = arm.follow(step)
    assert 0 < q[0, 0, 0] < 0.5  # lags after one hold
    band = arm.config.deadband_rad  # static friction stops it within the band around the command
    assert ((q[0, -1] - 0.5).abs() <= band + 1e-6).all()
    torch.testing.assert_close(q[0, -1], q[0, -5])  # at rest
    exact = SimulatedPhysicalArm(PhysicalArmConfig(encoder_resolution_rad=0.0, deadband_rad=0.0))
    torch.testing.assert_close(
        exact.follow(step)[0, -1], torch.tensor([0.5, 0.5]), atol=1e-4, rtol=0
    )


def test_physical_arm_tracks_a_slow_trajectory_closely_but_not_exactly():
    g = torch.Generator().manual_seed(0)
    omega = torch.cumsum(torch.randn(4, 250, 2, generator=g) * 0.05, 1)
    kin, phys = make_robot("kinematic").execute(omega), make_robot("physical").execute(omega)
    gap_cm = ((kin.end_effector_m - phys.end_effector_m) ** 2).sum(-1).mean().sqrt() * 100
    assert 0.3 < gap_cm < 3.0


def test_encoder_quantises_angles():
    quantum = 2 * math.pi / 4096
    q = SimulatedPhysicalArm().follow(torch.full((1, 5, 2), 0.3))
    torch.testing.assert_close(q / quantum, torch.round(q / quantum))


def test_unknown_arm_is_a_clear_error():
    with pytest.raises(ValueError, match="kinematic"):
        make_robot("scara")
