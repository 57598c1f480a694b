"""The fast episode (hand-written backward, batched eligibility sum) against the plain loop."""

import pytest
import torch

from l2l.eprop.eligibility import leaky_filter
from l2l.eprop.natural_eprop import meta_loss, run_episode
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.neurons import NeuronGroup, no_autapses
from l2l.eprop.recurrent import TRAJECTORIES_PER_CHUNK, simulate, spiking_run
from l2l.eprop.reference import straightforward_episode
from l2l.eprop.task import TaskConfig, sample_tasks


def _small(seed=0):
    g = torch.Generator().manual_seed(seed)
    trainee = Trainee(g, neurons=24).double()
    lsg = LearningSignalGenerator(
        g, signals=24, group=NeuronGroup(30, v_th=1.3, n_adaptive=9)
    ).double()
    with torch.no_grad():  # learning signals large enough that the update changes the second run
        lsg.w_out.mul_(300.0)
        lsg.w_in.mul_(4.0)
    config = TaskConfig(steps=60, hann_length=20)
    tasks = sample_tasks(3, g, config)
    tasks = type(tasks)(
        *(t.double() for t in (tasks.omega, tasks.angles, tasks.position_m, tasks.lsg_input))
    )
    return trainee, lsg, tasks


def _loss_and_grads(episode_fn, trainee, lsg, tasks):
    params = list(trainee.parameters()) + list(lsg.parameters())
    episode = episode_fn(trainee, lsg, tasks)
    loss, _ = meta_loss(episode, tasks)
    return episode, loss, torch.autograd.grad(loss, params)


@pytest.mark.parametrize("seed", [0, 1])
def test_fast_episode_gradients_match_autograd_through_plain_loop(seed):
    trainee, lsg, tasks = _small(seed)
    fast, loss_fast, grads_fast = _loss_and_grads(run_episode, trainee, lsg, tasks)
    plain, loss_plain, grads_plain = _loss_and_grads(straightforward_episode, trainee, lsg, tasks)
    # the test is only meaningful if neurons spike and the update changes the second run
    assert 0 < fast.second.z.mean() < 0.5
    assert (fast.theta_updated - fast.theta).abs().max() > 1e-3
    assert torch.equal(fast.second.z, plain.second.z)
    torch.testing.assert_close(loss_fast, loss_plain, rtol=1e-10, atol=0)
    for gf, gp in zip(grads_fast, grads_plain, strict=True):
        assert gp.abs().max() > 0
        torch.testing.assert_close(gf, gp, rtol=1e-7, atol=1e-9 * gp.abs().max().item())


@pytest.mark.parametrize(
    "per_trajectory,adaptive,threshold_gradient,batch",
    [
        (False, 0, True, 3),
        (True, 0, True, 3),
        (False, 5, True, 3),
        (False, 5, False, 3),
        (True, 5, False, TRAJECTORIES_PER_CHUNK + 3),  # per-trajectory weights in two chunks
    ],
)
def test_spiking_run_backward_matches_autograd(per_trajectory, adaptive, threshold_gradient, batch):
    torch.manual_seed(0)
    group = NeuronGroup(12, v_th=0.6, n_adaptive=adaptive, threshold_gradient=threshold_gradient)
    current = (torch.randn(batch, 40, 12) * 0.8).double().requires_grad_()
    shape = (batch, 12, 12) if per_trajectory else (12, 12)
    w = (torch.randn(*shape) * 0.4).double().requires_grad_()
    fast = spiking_run(current, no_autapses(w), group)
    plain = simulate(
        group,
        current.unbind(1),
        lambda d, z: (
            d
            + (
                torch.bmm(z.unsqueeze(1), no_autapses(w)).squeeze(1)
                if per_trajectory
                else z @ no_autapses(w)
            )
        ),
    )
    assert torch.equal(fast.z, plain.z)
    gz, gp = torch.randn_like(fast.z), torch.randn_like(fast.psi)
    for a, b in zip(
        torch.autograd.grad((fast.z * gz).sum() + (fast.psi * gp).sum(), (current, w)),
        torch.autograd.grad((plain.z * gz).sum() + (plain.psi * gp).sum(), (current, w)),
        strict=True,
    ):
        torch.testing.assert_close(a, b, rtol=1e-10, atol=1e-12)


def test_stopping_the_threshold_gradient_changes_only_the_gradients():
    """The authors' stop-gradient through the ALIF threshold: same spikes, other gradients."""
    torch.manual_seed(2)
    current = (torch.randn(3, 40, 12) * 0.8 + 0.3).double().requires_grad_()
    w = no_autapses(torch.randn(12, 12).double() * 0.4)
    runs = [
        spiking_run(current, w, NeuronGroup(12, v_th=0.6, n_adaptive=6, threshold_gradient=flag))
        for flag in (True, False)
    ]
    assert torch.equal(runs[0].z, runs[1].z) and runs[0].z.sum() > 0
    g = torch.randn_like(runs[0].z)
    with_grad, stopped = (torch.autograd.grad((run.z * g).sum(), current)[0] for run in runs)
    assert (with_grad - stopped).abs().max() > 1e-3 * with_grad.abs().max()


def test_spiking_run_refractoriness_and_strided_weights():
    """Refractory periods change the spikes (so the comparison above exercises them), and a
    per-trajectory slice of a larger tensor (as θ¹[:, 5:]) gives the same run as a copy."""
    torch.manual_seed(1)
    group = NeuronGroup(12, v_th=0.6)
    current = torch.randn(3, 40, 12).double() * 0.8 + 0.5
    theta = torch.randn(3, 17, 12).double() * 0.4
    w = no_autapses(theta[:, 5:])
    run = spiking_run(current, w, group)
    assert torch.equal(run.z, spiking_run(current, w.contiguous(), group).z)
    plain = simulate(
        group, current.unbind(1), lambda d, z: d + torch.bmm(z.unsqueeze(1), w).squeeze(1)
    )
    assert torch.equal(run.z, plain.z)
    torch.testing.assert_close(run.psi, plain.psi, rtol=1e-12, atol=1e-12)
    no_refractory = NeuronGroup(12, v_th=0.6, refractory_steps=0)
    assert not torch.equal(run.z, spiking_run(current, w, no_refractory).z)


@pytest.mark.parametrize("reverse", [False, True])
def test_leaky_filter_matches_loop(reverse):
    x = torch.randn(2, 30, 4, dtype=torch.float64, requires_grad=True)
    y = leaky_filter(x, 0.9, reverse=reverse)
    acc, expected = torch.zeros(2, 4, dtype=torch.float64), []
    for t in range(29, -1, -1) if reverse else range(30):
        acc = 0.9 * acc + x[:, t]
        expected.append(acc)
    expected = torch.stack(expected[::-1] if reverse else expected, 1)
    torch.testing.assert_close(y, expected, rtol=1e-12, atol=1e-12)
    g = torch.randn_like(y)
    torch.testing.assert_close(*(torch.autograd.grad((o * g).sum(), x)[0] for o in (y, expected)))


def test_bf16_backward_keeps_forward_and_approximates_gradients():
    trainee, lsg, tasks = _small()
    exact, loss_exact, grads_exact = _loss_and_grads(run_episode, trainee, lsg, tasks)
    approx, loss_approx, grads_approx = _loss_and_grads(
        lambda *a: run_episode(*a, bf16_backward=True), trainee, lsg, tasks
    )
    assert torch.equal(exact.second.z, approx.second.z)
    assert torch.equal(loss_exact, loss_approx)
    for ge, ga in zip(grads_exact, grads_approx, strict=True):
        assert (ge - ga).norm() <= 1e-2 * ge.norm()
    lsg_w_rec = len(list(trainee.parameters())) + 1
    assert not torch.equal(
        grads_exact[lsg_w_rec], grads_approx[lsg_w_rec]
    )  # the option is in effect
