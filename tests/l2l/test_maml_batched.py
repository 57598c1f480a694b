"""The fast batched MAML path — one body call for all tasks with per-group batch norm, and a
closed-form head inner loop — gives what plain per-task computation gives."""

from __future__ import annotations

import pytest
import torch
import torch.nn.functional as F
from torch import nn

from l2l.maml.algorithm import MAML
from l2l.maml.evaluate import BUNDLED_MODELS, bundled_checkpoint, load_meta_trained
from l2l.maml.train import ForwardWeights
from l2l.models import OmniglotCNN, group_relu_batch_norm
from l2l.omniglot.tasks import TaskBatch


def _batch(tasks: int, shots: int = 5, queries: int = 5, seed: int = 0) -> TaskBatch:
    g = torch.Generator().manual_seed(seed)

    def labels(k):
        return torch.arange(5).repeat_interleave(k).expand(tasks, -1)

    return TaskBatch(
        torch.rand(tasks, 5 * shots, 1, 28, 28, generator=g),
        labels(shots),
        torch.rand(tasks, 5 * queries, 1, 28, 28, generator=g),
        labels(queries),
    )


def _model(seed: int = 0, head_bias: bool = False) -> OmniglotCNN:
    torch.manual_seed(seed)
    model = OmniglotCNN()
    for m in model.modules():  # non-zero conv biases, so they matter
        if isinstance(m, nn.Conv2d):
            nn.init.uniform_(m.bias, -0.2, 0.2)
    if head_bias:
        model.head = nn.Linear(56, 5)
        nn.init.uniform_(model.head.bias, -0.5, 0.5)
    return model


def _per_task_loop(model: OmniglotCNN, batch: TaskBatch, steps: int, lr: float, first_order: bool):
    """The plain reference: one task at a time, nn.Module calls, autograd inner gradients."""
    losses = []
    for t in range(batch.tasks):
        head = dict(model.head.named_parameters())
        h_s, h_q = model.embed(batch.support_x[t]), model.embed(batch.query_x[t])
        for _ in range(steps):
            loss = F.cross_entropy(
                torch.func.functional_call(model.head, head, (h_s,)), batch.support_y[t]
            )
            grads = torch.autograd.grad(loss, list(head.values()), create_graph=not first_order)
            head = {n: p - lr * g for (n, p), g in zip(head.items(), grads, strict=True)}
        logits = torch.func.functional_call(model.head, head, (h_q,))
        losses.append(F.cross_entropy(logits, batch.query_y[t]))
    return torch.stack(losses).mean()


def _grads(module: nn.Module, loss: torch.Tensor) -> list[torch.Tensor]:
    return list(torch.autograd.grad(loss, list(module.parameters())))


def _assert_close_grads(got: list[torch.Tensor], want: list[torch.Tensor]) -> None:
    """Elementwise within 3e-5 of each tensor's largest entry: float32 rounding alone puts any
    two implementations ~1e-5 apart here (each is ~5e-6 from a float64 reference)."""
    for g, w in zip(got, want, strict=True):
        assert g.shape == w.shape
        assert (g - w).abs().max() <= 3e-5 * w.abs().max()


@pytest.mark.parametrize("first_order", [False, True])
@pytest.mark.parametrize("head_bias", [False, True])
def test_batched_equals_per_task_loop(first_order, head_bias):
    """Meta-loss and meta-gradient of every parameter, 3 tasks, chunks of 2 (a ragged last one)."""
    model = _model(head_bias=head_bias)
    batch = _batch(tasks=3)
    maml = MAML(model, inner_steps=3, inner_lr=0.4, first_order=first_order, task_chunk=2)
    assert maml.head == "head"
    loss, _ = maml.meta_loss(batch)
    reference = _per_task_loop(model, batch, steps=3, lr=0.4, first_order=first_order)
    torch.testing.assert_close(loss, reference, atol=0, rtol=1e-5)  # float64: 1e-14 apart
    _assert_close_grads(_grads(model, loss), _grads(model, reference))


def test_second_order_head_gradient_is_exact():
    """The closed-form inner update differentiates like autograd's create_graph gradient: the
    head's meta-gradient (which carries the second-order term) matches in float64."""
    model = _model().double()
    batch = _batch(tasks=3)
    batch = TaskBatch(
        batch.support_x.double(), batch.support_y, batch.query_x.double(), batch.query_y
    )
    loss, _ = MAML(model, inner_steps=4, inner_lr=0.5).meta_loss(batch)
    reference = _per_task_loop(model, batch, steps=4, lr=0.5, first_order=False)
    for g, w in zip(_grads(model, loss), _grads(model, reference), strict=True):
        torch.testing.assert_close(g, w, atol=1e-10, rtol=1e-9)


@pytest.mark.parametrize("first_order", [False, True])
def test_4bit_transform_matches_generic_autograd_path(first_order):
    """With stochastic 4-bit weights (same generator seed → same draws), the closed-form path
    chains through the straight-through transform exactly as autograd does on the full model.

    In float64: in float32 the two paths' rounding (their sums run in other orders, and the
    order depends on the CPU's kernels) can tip a weight across a rounding threshold, which
    changes that weight's 4-bit level and the gradients with it."""
    model = _model(seed=1).double()
    batch = _batch(tasks=3, shots=3, queries=4)  # support and query sizes differ
    batch = TaskBatch(
        batch.support_x.double(), batch.support_y, batch.query_x.double(), batch.query_y
    )
    results = []
    for embed in ("embed_groups", None):
        maml = MAML(
            model,
            inner_steps=2,
            first_order=first_order,
            weight_transform=ForwardWeights(
                model, bits=4, noise=0.0, seed=7, device=torch.device("cpu")
            ),
            embed=embed,
        )
        loss, _ = maml.meta_loss(batch)
        results.append((loss, _grads(model, loss)))
    (fast, fast_grads), (generic, generic_grads) = results
    torch.testing.assert_close(fast, generic, atol=1e-6, rtol=1e-6)
    _assert_close_grads(fast_grads, generic_grads)


def test_step_accuracy_without_grad_matches_generic_path():
    model = _model(seed=2)
    batch = _batch(tasks=4)
    fast = MAML(model, inner_steps=5, inner_lr=0.5).step_accuracy(batch)
    generic = MAML(model, inner_steps=5, inner_lr=0.5, embed=None).step_accuracy(batch)
    assert fast.shape == (6, 4) and torch.equal(fast, generic)


def test_embed_groups_equals_embed_per_group():
    """Values (float32, and float64 to rounding) and gradients (float64: in float32 a max-pool
    near-tie may route a gradient elsewhere); each group's statistics are its own."""
    model = _model(seed=3)
    x = torch.rand(4, 25, 1, 28, 28)
    grouped = model.embed_groups(x)
    torch.testing.assert_close(
        grouped, torch.stack([model.embed(g) for g in x]), atol=3e-5, rtol=1e-5
    )
    other = x.clone()
    other[2] = other[2] * 0.5 + 0.3
    changed = model.embed_groups(other)
    assert torch.equal(changed[[0, 1, 3]], grouped[[0, 1, 3]])
    assert not torch.allclose(changed[2], grouped[2])
    model, x = model.double(), x.double()
    grouped, alone = model.embed_groups(x), torch.stack([model.embed(g) for g in x])
    torch.testing.assert_close(grouped, alone, atol=1e-12, rtol=0)
    weights = torch.randn_like(alone)
    for g, w in zip(
        _grads(model.features, (grouped * weights).sum()),
        _grads(model.features, (alone * weights).sum()),
        strict=True,
    ):
        torch.testing.assert_close(g, w, atol=1e-10, rtol=1e-9)


def test_group_relu_batch_norm_is_relu_and_batch_norm_per_group():
    gen = torch.Generator().manual_seed(0)  # no entry within gradcheck's step of the ReLU kink
    h = torch.randn(12, 7, 5, 5, dtype=torch.float64, generator=gen).mul(3).add(0.5)
    h = h.clone(memory_format=torch.channels_last).requires_grad_()
    y = group_relu_batch_norm(h, 3, 1e-5)
    bn = nn.BatchNorm2d(7, affine=False, track_running_stats=False).double()
    want = torch.cat([bn(part.relu()) for part in h.chunk(3)])
    torch.testing.assert_close(y, want, atol=1e-12, rtol=0)
    assert y.is_contiguous(memory_format=torch.channels_last)
    assert torch.autograd.gradcheck(lambda t: group_relu_batch_norm(t, 3, 1e-5), (h,))
    # any layout in, any gradient layout back: the same numbers
    weights = torch.randn(want.shape, dtype=torch.float64, generator=gen)
    (g_want,) = torch.autograd.grad((want * weights).sum(), h)
    flat = h.detach().contiguous().requires_grad_()
    out = group_relu_batch_norm(flat, 3, 1e-5)
    (g_flat,) = torch.autograd.grad((out * weights.contiguous()).sum(), flat)
    torch.testing.assert_close(out, want, atol=1e-12, rtol=0)
    torch.testing.assert_close(g_flat, g_want, atol=1e-12, rtol=0)
    # differentiable once only: a second derivative raises instead of being silently wrong
    (g,) = torch.autograd.grad(group_relu_batch_norm(h, 3, 1e-5).pow(3).sum(), h, create_graph=True)
    with pytest.raises(RuntimeError):
        g.sum().backward()


def test_heads_that_are_not_linear_take_the_generic_path():
    model = _model()
    model.head = nn.Sequential(nn.Linear(56, 5, bias=False))
    maml = MAML(model, inner_steps=1)
    assert maml.head is None
    loss, _ = maml.meta_loss(_batch(tasks=2))
    assert torch.isfinite(loss)


@pytest.mark.parametrize("name", BUNDLED_MODELS)
def test_bundled_checkpoints_load_into_the_model(name):
    model = load_meta_trained(bundled_checkpoint(name)).model
    x = torch.rand(2, 25, 1, 28, 28)
    with torch.no_grad():
        torch.testing.assert_close(
            model.embed_groups(x), torch.stack([model.embed(g) for g in x]), atol=3e-5, rtol=1e-5
        )
