"""MAML (Finn et al. 2017) for any ``nn.Module``, batched over the tasks of a meta-batch.

Inner loop, per task τ, on the adapted parameters φ (the rest, ψ, stay shared):

    φ_τ^(s+1) = φ_τ^(s) − α ∇_φ L(support_τ; ψ, φ_τ^(s)),   φ_τ^(0) = φ,   s = 0 … n−1

with L the cross-entropy averaged over the support batch; the meta-loss is the query
cross-entropy at φ_τ^(n), averaged over tasks. Second order (default) differentiates through
the inner updates; first order treats the inner gradients as constants.

All tasks run at once: adapted parameters carry a leading task dimension. In general the model
is evaluated with ``torch.func.vmap`` over tasks, so every batch-norm layer sees exactly one
task's batch (numerically the same as running the tasks one by one). When only a final linear
layer adapts (the study's dense head) and the model has an ``embed_groups`` method giving that
layer's input for many batch-norm groups at once, the body runs once, as plain batched convs,
for support and query of all tasks; the inner loop then touches only the head, with its
cross-entropy gradient in closed form (batched small matmuls, differentiable to second order).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence

import torch
import torch.nn.functional as F
from torch import nn
from torch.func import functional_call, vmap

from l2l.omniglot.tasks import TaskBatch
from nmhw.errors import ConfigError

WeightTransform = Callable[[str, torch.Tensor], torch.Tensor]
"""(parameter name, tensor) → what the forward pass uses; adapted tensors carry a leading tasks
axis."""


class _Method(nn.Module):
    """Exposes ``module.<method>`` as a forward, so ``functional_call`` can run it."""

    def __init__(self, module: nn.Module, method: str) -> None:
        super().__init__()
        self.module = module
        self.method = method

    def forward(self, *args: torch.Tensor) -> torch.Tensor:
        return getattr(self.module, self.method)(*args)


def task_losses(logits: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """Cross-entropy per task, mean over its examples: (tasks, examples, ways) → (tasks,)."""
    per_example = F.cross_entropy(logits.flatten(0, 1), labels.flatten(), reduction="none")
    return per_example.view(labels.shape).mean(dim=1)


def head_residual(probs: torch.Tensor, labels: torch.Tensor) -> torch.Tensor:
    """(softmax − onehot) / n for outputs ``probs`` (…, n, ways): the mean cross-entropy of a
    linear head has ∂L/∂W = residualᵀ h and ∂L/∂b = Σ residual. The on-chip delta rule and the
    batched inner loop both step along it."""
    return (probs - F.one_hot(labels, probs.shape[-1]).to(probs.dtype)) / probs.shape[-2]


class MAML:
    """Model-agnostic meta-learning around ``model``.

    ``adapt``: the parameters of the inner loop — a submodule name (``"head"``, the default),
    a list of parameter-name prefixes, or ``"all"`` for full-network MAML.
    ``weight_transform``: applied to every parameter in each forward pass (the body once per
    meta-batch, adapted weights after every inner update), e.g. 4-bit stochastic rounding or
    weight noise; it gets each parameter's name.
    ``embed``: the model's method mapping (groups, n, …) inputs to the head's input
    (groups, n, features), each group normalised on its own (see ``OmniglotCNN.embed_groups``);
    None, or a head that is not an ``nn.Linear``, selects the generic path.
    ``task_chunk``: tasks per body call (None: all at once). On a CPU whose cache one big
    batch overflows, smaller chunks can be faster; results are the same.
    """

    def __init__(
        self,
        model: nn.Module,
        *,
        adapt: str | Sequence[str] = "head",
        inner_steps: int = 4,
        inner_lr: float = 0.1,
        first_order: bool = False,
        weight_transform: WeightTransform | None = None,
        embed: str | None = "embed_groups",
        task_chunk: int | None = None,
    ) -> None:
        if inner_steps < 0:
            raise ConfigError(f"inner_steps must be ≥ 0, got {inner_steps}")
        self.model = model
        self.inner_steps = inner_steps
        self.inner_lr = inner_lr
        self.first_order = first_order
        self.weight_transform = weight_transform
        self.transform = weight_transform or (lambda _name, w: w)
        self.task_chunk = task_chunk
        names = [n for n, _ in model.named_parameters()]
        if adapt == "all":
            prefixes: tuple[str, ...] = ("",)
        elif isinstance(adapt, str):
            prefixes = (adapt + ".",)
        else:
            prefixes = tuple(p if p.endswith(".") or p in names else p + "." for p in adapt)
        self.adapted = [n for n in names if any(n == p or n.startswith(p) for p in prefixes)]
        if not self.adapted:
            raise ConfigError(
                f"adapt={adapt!r} selects no parameter of {type(model).__name__}; names: {names}"
            )
        self.shared = [n for n in names if n not in self.adapted]
        self.head: str | None = None
        if (
            isinstance(adapt, str)
            and adapt != "all"
            and embed is not None
            and callable(getattr(model, embed, None))
            and isinstance(model.get_submodule(adapt), nn.Linear)
        ):
            self.head = adapt
            self._embedder = _Method(model, embed)

    # ---- forward passes, batched over tasks --------------------------------------------------

    def _features(
        self, shared: dict[str, torch.Tensor], batch: TaskBatch
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Head inputs (tasks, examples, features) of support and query; the support and the
        query set of each task are separate batch-norm groups, as when embedded one by one."""
        params = {"module." + n: t for n, t in shared.items()}

        def embed(x: torch.Tensor) -> torch.Tensor:
            return functional_call(self._embedder, params, (x,), strict=False)

        chunk = self.task_chunk or batch.tasks
        support, query = [], []
        for start in range(0, batch.tasks, chunk):
            part = batch.shard(start, start + chunk)
            if part.support_x.shape == part.query_x.shape:
                both = embed(torch.stack([part.support_x, part.query_x], 1).flatten(0, 1))
                h_s, h_q = both.unflatten(0, (-1, 2)).unbind(1)
            else:
                h_s, h_q = embed(part.support_x), embed(part.query_x)
            support.append(h_s)
            query.append(h_q)
        return torch.cat(support), torch.cat(query)

    def _head_logits(self, weights: dict[str, torch.Tensor], h: torch.Tensor) -> torch.Tensor:
        logits = h @ weights[f"{self.head}.weight"].transpose(1, 2)
        bias = weights.get(f"{self.head}.bias")
        return logits if bias is None else logits + bias.unsqueeze(1)

    def _head_grads(
        self, weights: dict[str, torch.Tensor], h: torch.Tensor, labels: torch.Tensor
    ) -> list[torch.Tensor]:
        """Gradient of each task's mean support cross-entropy w.r.t. the (transformed) head in
        closed form — ∂L/∂W = (softmax − onehot)ᵀ h / n, ∂L/∂b = Σ (softmax − onehot) / n —
        built from differentiable ops, so the meta-gradient through it is exactly second order,
        without ``autograd.grad(create_graph=True)`` on the graph of a batched forward."""
        residual = head_residual(torch.softmax(self._head_logits(weights, h), -1), labels)
        grads = {f"{self.head}.weight": residual.transpose(1, 2) @ h}
        if f"{self.head}.bias" in weights:
            grads[f"{self.head}.bias"] = residual.sum(1)
        return [grads[n] for n in weights]

    def _model_logits(
        self, shared: dict[str, torch.Tensor], fast: dict[str, torch.Tensor], x: torch.Tensor
    ) -> torch.Tensor:
        return vmap(
            lambda p, xg: functional_call(self.model, {**shared, **p}, (xg,)),
            chunk_size=self.task_chunk,
        )(fast, x)

    # ---- the algorithm -----------------------------------------------------------------------

    def query_logits(
        self,
        batch: TaskBatch,
        *,
        params: dict[str, torch.Tensor] | None = None,
        all_steps: bool = False,
    ) -> list[torch.Tensor]:
        """Query logits (tasks, queries, ways) after the inner loop — or after each of steps
        0 … n when ``all_steps``. Differentiable w.r.t. ``params`` (default: the model's own)."""
        if params is None:
            params = dict(self.model.named_parameters())
        tasks = batch.tasks
        shared = {n: self.transform(n, params[n]) for n in self.shared}
        fast = {n: params[n].unsqueeze(0).expand(tasks, *params[n].shape) for n in self.adapted}
        if self.head is not None:
            inputs_s, inputs_q = self._features(shared, batch)
            logits = self._head_logits
        else:
            inputs_s, inputs_q = batch.support_x, batch.query_x

            def logits(f: dict[str, torch.Tensor], inputs: torch.Tensor) -> torch.Tensor:
                return self._model_logits(shared, f, inputs)

        outputs = []
        with torch.enable_grad():
            create_graph = not self.first_order and any(t.requires_grad for t in params.values())
            fast = {
                n: t if t.requires_grad else t.clone().requires_grad_() for n, t in fast.items()
            }
            for _ in range(self.inner_steps):
                weights = {n: self.transform(n, t) for n, t in fast.items()}
                if all_steps:
                    outputs.append(logits(weights, inputs_q))
                if self.head is None:
                    loss = task_losses(logits(weights, inputs_s), batch.support_y).sum()
                    grads = torch.autograd.grad(
                        loss, list(fast.values()), create_graph=create_graph
                    )
                else:
                    grads = self._head_grads(weights, inputs_s, batch.support_y)
                    if not create_graph:
                        grads = [g.detach() for g in grads]
                    if self.weight_transform is not None:  # chain rule through the transform
                        grads = torch.autograd.grad(
                            list(weights.values()),
                            list(fast.values()),
                            grads,
                            create_graph=create_graph,
                        )
                fast = {
                    n: t - self.inner_lr * g for (n, t), g in zip(fast.items(), grads, strict=True)
                }
            outputs.append(logits({n: self.transform(n, t) for n, t in fast.items()}, inputs_q))
        return outputs

    def meta_loss(self, batch: TaskBatch) -> tuple[torch.Tensor, torch.Tensor]:
        """(mean query loss over tasks — differentiable, mean query accuracy) after adaptation."""
        logits = self.query_logits(batch)[-1]
        loss = task_losses(logits, batch.query_y).mean()
        accuracy = (logits.argmax(-1) == batch.query_y).float().mean()
        return loss, accuracy.detach()

    @torch.no_grad()
    def step_accuracy(self, batch: TaskBatch) -> torch.Tensor:
        """Query accuracy per task after each inner step 0 … n: (steps + 1, tasks)."""
        params = {n: p.detach() for n, p in self.model.named_parameters()}
        logits = self.query_logits(batch, params=params, all_steps=True)
        return torch.stack([(lg.argmax(-1) == batch.query_y).float().mean(-1) for lg in logits])
