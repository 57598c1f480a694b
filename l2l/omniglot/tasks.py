"""N-way K-shot tasks with a query set, sampled in one vectorised draw per meta-batch."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from nmhw.errors import ConfigError


@dataclass(frozen=True)
class TaskBatch:
    """``tasks`` few-shot tasks. Support ``x`` (tasks, ways·shots, 1, 28, 28) float in [0, 1],
    labels (tasks, ways·shots) in 0..ways-1; the query set likewise with ``queries`` per class."""

    support_x: torch.Tensor
    support_y: torch.Tensor
    query_x: torch.Tensor
    query_y: torch.Tensor

    @property
    def tasks(self) -> int:
        return self.support_x.shape[0]

    def shard(self, start: int, stop: int) -> TaskBatch:
        return TaskBatch(
            *(t[start:stop] for t in (self.support_x, self.support_y, self.query_x, self.query_y))
        )

    def to(self, device: torch.device | str) -> TaskBatch:
        return TaskBatch(
            *(t.to(device) for t in (self.support_x, self.support_y, self.query_x, self.query_y))
        )


DRAWS = ("distinct", "authors")
"""How the classes and images of a task are drawn. ``distinct``: distinct classes, distinct
images. ``authors``: as the authors' evaluation draws them (their ``omniglot_v2.py``), for
comparing with their figures only — classes with replacement (a task may hold one character
under two labels), and all query slots of a class hold the same image, so the query batch's
statistics are those of one image per class (SPEC §3a)."""

MAX_TASKS = 10_000
"""The most tasks one evaluation draws: they are drawn at once, a 5-way 5-shot task's images
about 160 kB (10,000: 1.6 GB)."""


class TaskSampler:
    """Distinct classes per task, distinct images per class (support and query disjoint); or,
    with ``draw="authors"``, the authors' draw (:data:`DRAWS`).

    With ``rotate`` every class of a task is turned by one random multiple of 90°, so rotations
    act as new classes (meta-training, SPEC §3). All randomness comes from ``generator``, so a
    seeded sampler — and a resumed one, via :meth:`state` — draws the same tasks.
    """

    def __init__(
        self,
        images: torch.Tensor,
        *,
        ways: int = 5,
        shots: int = 5,
        queries: int = 5,
        rotate: bool = False,
        seed: int = 0,
        draw: str = "distinct",
    ) -> None:
        if draw not in DRAWS:
            raise ConfigError(f"unknown task draw {draw!r}; use one of {', '.join(DRAWS)}")
        classes, drawers = images.shape[:2]
        if ways > classes:
            raise ConfigError(
                f"{ways}-way tasks need at least {ways} classes; the split has {classes}"
            )
        if shots + queries > drawers:
            raise ConfigError(
                f"{shots} shots + {queries} queries exceed the {drawers} images per class"
            )
        self.images = images
        self.ways, self.shots, self.queries, self.rotate = ways, shots, queries, rotate
        self.draw = draw
        self.generator = torch.Generator().manual_seed(seed)

    def state(self) -> torch.Tensor:
        return self.generator.get_state()

    def set_state(self, state: torch.Tensor) -> None:
        self.generator.set_state(state)

    def sample(self, tasks: int) -> TaskBatch:
        g, n, k, q = self.generator, self.ways, self.shots, self.queries
        classes, drawers = self.images.shape[:2]
        if self.draw == "authors":
            cls = torch.randint(classes, (tasks, n), generator=g)  # with replacement
        else:
            cls = torch.rand(tasks, classes, generator=g).argsort(dim=1)[:, :n]  # (T, N) distinct
        idx = torch.rand(tasks, n, drawers, generator=g).argsort(dim=2)[
            :, :, : k + q
        ]  # (T, N, K+Q)
        if self.draw == "authors":
            idx[:, :, k:] = idx[:, :, k : k + 1].clone()  # one query image in every query slot
        x = self.images[cls.unsqueeze(-1), idx].float().div_(255)  # (T, N, K+Q, 28, 28)
        if self.rotate:
            turns = torch.randint(0, 4, (tasks, n), generator=g)
            for r in (1, 2, 3):
                sel = turns == r
                x[sel] = torch.rot90(x[sel], r, dims=(-2, -1))
        labels = torch.arange(n).view(1, n, 1)
        y_s = labels.expand(tasks, n, k).reshape(tasks, n * k)
        y_q = labels.expand(tasks, n, q).reshape(tasks, n * q)
        side = x.shape[-1]
        return TaskBatch(
            support_x=x[:, :, :k].reshape(tasks, n * k, 1, side, side),
            support_y=y_s,
            query_x=x[:, :, k:].reshape(tasks, n * q, 1, side, side),
            query_y=y_q,
        )
