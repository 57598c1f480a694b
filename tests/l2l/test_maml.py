"""MAML: batched tasks equal tasks run alone, head path equals the generic path, 4-bit rounding."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from l2l.maml.algorithm import MAML, task_losses
from l2l.maml.quantize import quantize_ste, stochastic_round_4bit
from l2l.models import OmniglotCNN
from l2l.omniglot.tasks import TaskBatch
from nmhw.errors import ConfigError


def _batch(
    tasks: int = 3, ways: int = 5, shots: int = 5, queries: int = 5, seed: int = 0
) -> TaskBatch:
    g = torch.Generator().manual_seed(seed)

    def labels(k):
        return torch.arange(ways).repeat_interleave(k).expand(tasks, -1)

    return TaskBatch(
        support_x=torch.rand(tasks, ways * shots, 1, 28, 28, generator=g),
        support_y=labels(shots),
        query_x=torch.rand(tasks, ways * queries, 1, 28, 28, generator=g),
        query_y=labels(queries),
    )


def _per_task_reference(
    model: OmniglotCNN, batch: TaskBatch, steps: int, lr: float
) -> torch.Tensor:
    """Plain second-order MAML on the head, one task at a time through nn.Module calls."""
    losses = []
    for t in range(batch.tasks):
        w = model.head.weight
        h_s, h_q = model.embed(batch.support_x[t]), model.embed(batch.query_x[t])
        for _ in range(steps):
            loss = F.cross_entropy(h_s @ w.T, batch.support_y[t])
            (g,) = torch.autograd.grad(loss, w, create_graph=True)
            w = w - lr * g
        losses.append(F.cross_entropy(h_q @ w.T, batch.query_y[t]))
    return torch.stack(losses).mean()


def _grads(model: nn.Module, loss: torch.Tensor) -> list[torch.Tensor]:
    return [g.clone() for g in torch.autograd.grad(loss, list(model.parameters()))]


def test_batched_tasks_equal_tasks_run_alone():
    """Per-task batch norm in the batched path: same meta-loss and meta-gradient as a per-task
    loop."""
    torch.manual_seed(0)
    model = OmniglotCNN()
    batch = _batch(tasks=2)
    loss, _ = MAML(model, inner_steps=2, inner_lr=0.1).meta_loss(batch)
    reference = _per_task_reference(model, batch, steps=2, lr=0.1)
    assert torch.allclose(loss, reference, atol=1e-6)
    chunked, _ = MAML(model, inner_steps=2, inner_lr=0.1, task_chunk=1).meta_loss(batch)
    assert torch.allclose(chunked, loss, atol=1e-6)
    for g, r in zip(_grads(model, loss), _grads(model, reference), strict=True):
        assert torch.allclose(g, r, atol=1e-5, rtol=1e-4)


def test_batch_norm_statistics_are_per_task():
    """Changing one task's images must not change another task's outputs."""
    torch.manual_seed(0)
    maml = MAML(OmniglotCNN(), inner_steps=1)
    batch = _batch(tasks=2)
    other = TaskBatch(
        batch.support_x.clone(), batch.support_y, batch.query_x.clone(), batch.query_y
    )
    other.support_x[1] *= 0.3
    other.query_x[1] += 0.5
    a = maml.query_logits(batch)[-1]
    b = maml.query_logits(other)[-1]
    assert torch.equal(a[0], b[0]) and not torch.allclose(a[1], b[1])


def test_shared_body_path_equals_generic_path():
    torch.manual_seed(1)
    model = OmniglotCNN()
    batch = _batch(tasks=2, shots=3, queries=4)  # support and query sizes differ
    fast, _ = MAML(model, inner_steps=2).meta_loss(batch)
    generic, _ = MAML(model, inner_steps=2, embed=None).meta_loss(batch)
    assert MAML(model).head == "head" and MAML(model, embed=None).head is None
    assert torch.allclose(fast, generic, atol=1e-6)
    for g, r in zip(_grads(model, fast), _grads(model, generic), strict=True):
        assert torch.allclose(g, r, atol=1e-5, rtol=1e-4)


def test_first_order_drops_second_derivatives():
    torch.manual_seed(2)
    model = OmniglotCNN()
    batch = _batch(tasks=2)
    second = _grads(model, MAML(model, inner_steps=2).meta_loss(batch)[0])
    first = _grads(model, MAML(model, inner_steps=2, first_order=True).meta_loss(batch)[0])
    assert not torch.allclose(second[-1], first[-1])
    # FOMAML's head gradient is the query gradient at the adapted weights
    maml = MAML(model, inner_steps=2, first_order=True)
    params = {n: p.detach() for n, p in model.named_parameters()}
    w = params["head.weight"].clone()
    h_s = torch.stack([model.embed(x) for x in batch.support_x]).detach()
    h_q = torch.stack([model.embed(x) for x in batch.query_x]).detach()
    expected = torch.zeros_like(w)
    for t in range(2):
        wt = w.clone()
        for _ in range(2):
            wt.requires_grad_(True)
            (g,) = torch.autograd.grad(F.cross_entropy(h_s[t] @ wt.T, batch.support_y[t]), wt)
            wt = (wt - 0.1 * g).detach()
        wt.requires_grad_(True)
        (g,) = torch.autograd.grad(F.cross_entropy(h_q[t] @ wt.T, batch.query_y[t]), wt)
        expected += g / 2
    assert torch.allclose(first[-1], expected, atol=1e-6)
    assert maml.first_order


def test_full_network_and_any_module():
    torch.manual_seed(3)
    mlp = nn.Sequential(nn.Flatten(), nn.Linear(784, 16), nn.ReLU(), nn.Linear(16, 5))
    batch = _batch(tasks=2)
    for adapt in ("all", ["3"], ["1.weight"]):
        maml = MAML(mlp, adapt=adapt, inner_steps=3, inner_lr=0.5, embed=None)
        assert maml.adapted and maml.head is None
        loss, _ = maml.meta_loss(batch)
        loss.backward()
        assert all(p.grad is not None for p in mlp.parameters())
        mlp.zero_grad()
    assert MAML(mlp, adapt="all").adapted == [n for n, _ in mlp.named_parameters()]
    with pytest.raises(ConfigError, match="selects no parameter"):
        MAML(mlp, adapt="head")


def test_inner_loop_learns_the_support_set():
    torch.manual_seed(4)
    maml = MAML(OmniglotCNN(), inner_steps=10, inner_lr=0.5)
    batch = _batch(tasks=2)
    same = TaskBatch(batch.support_x, batch.support_y, batch.support_x, batch.support_y)
    acc = maml.step_accuracy(same)
    assert acc.shape == (11, 2)
    assert acc[-1].mean() > acc[0].mean() and acc[-1].mean() >= 0.9


def test_task_losses_mean_per_task():
    logits = torch.randn(3, 4, 5)
    labels = torch.randint(0, 5, (3, 4))
    expected = torch.stack([F.cross_entropy(logits[t], labels[t]) for t in range(3)])
    assert torch.allclose(task_losses(logits, labels), expected)


def test_4bit_rounding_levels_unbiased_and_straight_through():
    g = torch.Generator().manual_seed(0)
    w = torch.tensor([-2.0, -0.93, -0.3, 0.0, 0.01, 0.26, 0.8, 0.9])
    draws = torch.stack([stochastic_round_4bit(w, g) for _ in range(4000)])
    k = draws * 8
    assert torch.equal(k, k.round()) and k.min() >= -8 and k.max() <= 7
    assert draws[:, 0].eq(-1).all() and draws[:, -1].eq(0.875).all()  # clipped at the range ends
    inside = slice(2, 7)
    # unbiased inside the range: |mean - w| below 5 standard errors of a ±1/16 uniform error
    se = (1 / 8) / (12**0.5) / 4000**0.5 * 2
    assert ((draws[:, inside].mean(0) - w[inside]).abs() < 5 * se).all()
    v = torch.tensor([0.3, -0.2], requires_grad=True)
    (quantize_ste(v, g) * torch.tensor([2.0, 3.0])).sum().backward()
    assert torch.equal(v.grad, torch.tensor([2.0, 3.0]))
