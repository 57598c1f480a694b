import math

import pytest
import torch

from l2l.cli import main
from l2l.eprop.task import TaskConfig, clock, hann_smooth, position_code, sample_tasks
from l2l.robot import JOINT_LIMITS_RAD, forward_kinematics, within_limits, workspace_bounds


def test_clock_fires_five_neurons_in_turn_at_100_hz():
    x = clock(250)
    assert x.shape == (250, 5) and x.sum() == 25
    for k in range(5):
        assert torch.nonzero(x[:, k]).flatten().tolist() == [
            50 * k + d for d in (0, 10, 20, 30, 40)
        ]


def test_clock_of_the_authors_249_step_trials_keeps_the_50_ms_windows():
    assert torch.equal(clock(249), clock(250)[:249])


def test_hann_smoothing_preserves_constants_away_from_the_start_and_starts_from_rest():
    raw = torch.ones(1, 250, dtype=torch.float64)
    out = hann_smooth(raw, 120)
    assert out.shape == raw.shape
    torch.testing.assert_close(out[0, 100:], torch.ones(150, dtype=torch.float64))
    assert out[0, 0] < 0.6  # half the window still sees the zero padding


def test_a_window_longer_than_the_run_is_a_clear_error(tmp_path, capsys):
    with pytest.raises(ValueError, match="hann_length 120 steps.*longer than a run"):
        TaskConfig(steps=30)
    with pytest.raises(ValueError, match="less than or equal to 1000"):  # no safe targets
        TaskConfig(steps=1001)
    args = ["eprop", "train", "--run-dir", str(tmp_path), "--steps", "30", "--no-progress"]
    assert main(args) != 0
    assert "give at least 120 steps" in capsys.readouterr().err
    assert not (tmp_path / "checkpoint.pt").exists()


def test_targets_are_safe_smooth_and_have_the_published_scale():
    g = torch.Generator().manual_seed(0)
    tasks = sample_tasks(300, g)
    assert bool(within_limits(tasks.angles).all())
    torch.testing.assert_close(tasks.position_m, forward_kinematics(tasks.angles))
    # W₀ = 0 and the zero front padding: targets start nearly at rest
    assert tasks.omega[:, 0].pow(2).mean().sqrt() < 0.4 * tasks.omega.pow(2).mean().sqrt()
    assert (tasks.omega.diff(dim=1).abs().max()) < 0.1  # smooth
    # without the safeguard about half the targets leave the safe range (SPEC §4a); RMS ~0.7 rad/s
    raw = sample_tasks(600, g, TaskConfig(resample_unsafe=False))
    unsafe = 1 - within_limits(raw.angles).float().mean()
    assert 0.35 < unsafe < 0.6
    assert 0.55 < raw.omega.pow(2).mean().sqrt() < 0.85


def test_joint_limits_are_those_of_the_study():
    assert JOINT_LIMITS_RAD == (math.radians(130), math.radians(70))


def test_onehot_code_has_three_active_regions_firing_at_100_hz():
    g = torch.Generator().manual_seed(1)
    tasks = sample_tasks(4, g)
    code = tasks.lsg_input[..., 5:]
    assert code.shape == (4, 250, 48)
    assert torch.equal(code[:, ::10].sum(-1), torch.full((4, 25), 3.0))
    assert code.sum() == 4 * 25 * 3
    for axis in range(3):
        assert torch.equal(code[:, ::10, 16 * axis : 16 * (axis + 1)].sum(-1), torch.ones(4, 25))


def test_binary_code_is_the_authors_16_bit_code():
    p = torch.tensor([[[0.5, -0.25, 0.0]]])
    code = position_code(p, "binary").view(3, 16)
    for c, bits in zip((0.5, -0.25, 0.0), code, strict=True):
        value = int(sum(int(b) << i for i, b in enumerate(bits)))  # neuron k carries bit k
        assert value == math.floor((c + 1) * 2**15)


def test_binary_code_drops_bits_above_the_16th_as_the_authors_code_does():
    """The tip's z exceeds 1 m when the shoulder is raised (about 15 % of the targets within the
    joint limits); their code keeps bits 0…15 of ⌊(z + 1)·2^15⌋, and their LSG learnt that."""
    z = torch.tensor([1.05, 1.176])
    code = position_code(torch.stack([z, z, z], -1).unsqueeze(-2), "binary").view(2, 3, 16)
    for c, bits in zip(z.tolist(), code[:, 2], strict=True):
        value = int(sum(int(b) << i for i, b in enumerate(bits)))
        assert value == math.floor((c + 1) * 2**15) % 2**16
    assert not torch.equal(code[0], code[1])


def test_the_arm_reaches_heights_whose_codes_do_not_collide():
    lo, hi = workspace_bounds()
    assert hi[2] > 1.0  # the code wraps for the highest positions…
    assert hi[2] - 2.0 < lo[2]  # …onto heights below any the arm reaches


def test_sampling_is_reproducible():
    a = sample_tasks(5, torch.Generator().manual_seed(3))
    b = sample_tasks(5, torch.Generator().manual_seed(3))
    assert torch.equal(a.omega, b.omega) and torch.equal(a.lsg_input, b.lsg_input)
