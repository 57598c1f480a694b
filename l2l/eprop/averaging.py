"""A running average of the weights a meta-training run visits, validated beside them.

At the study's rates Adam leaves the weights wandering about a basin: the study run's
validations 250 iterations apart swing between 2.3 and 3.4 cm. The mean of its iterates
validates far better: resumed at 17,661 with the average on, at 17,750 the mean of the last 89
iterates had a validation loss of 0.00191 (1.98 cm) against the weights' 0.00239 (2.93 cm), at
18,000 0.00199 (1.96 cm) against 0.00228 (2.38 cm) (the history's ``val_average_*`` and
``val_*``). The average is the mean of every iterate since it started until it holds
``1 / (1 - decay)`` of them, then an exponential average over about that many
(``torch.optim.swa_utils``).

Checkpoints keep it exactly, or, when the run saves Adam's moments in bfloat16 to stay small, as
its bfloat16 offset from the weights: the offset is a few per cent of the weights, so its
rounding is that much smaller than rounding the average itself.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import torch
from torch import nn
from torch.optim.swa_utils import AveragedModel

from l2l.eprop.checkpoint import networks_from
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.training import load_weights
from nmhw.errors import StateError

PARTS = ("trainee", "lsg")


def _mean_then_exponential(decay: float):
    """``AveragedModel``'s update: the running mean, until its weight 1/(n+1) falls to 1 − decay."""

    def update(averaged: Sequence[torch.Tensor], current: Sequence[torch.Tensor], n) -> None:
        weight = max(1.0 - decay, 1.0 / (float(n) + 1.0))
        for a, c in zip(averaged, current, strict=True):
            a.lerp_(c, weight)

    return update


class WeightAverage:
    """The average of ``trainee``'s and ``lsg``'s weights over the iterations it is updated."""

    def __init__(
        self,
        trainee: Trainee,
        lsg: LearningSignalGenerator,
        decay: float,
        saved: dict[str, Any] | None = None,
    ) -> None:
        self._source = nn.ModuleDict({"trainee": trainee, "lsg": lsg})
        self._model = AveragedModel(self._source, multi_avg_fn=_mean_then_exponential(decay))
        if saved is not None:
            for part in PARTS:
                weights = saved[part]
                if saved["relative"]:
                    iterate = self._source[part].state_dict()
                    weights = {k: iterate[k] + v.to(iterate[k]) for k, v in weights.items()}
                load_weights(self._model.module[part], weights, "the checkpoint's weight average")
            self._model.n_averaged.fill_(int(saved["iterations"]))

    @property
    def iterations(self) -> int:
        """How many iterates the average holds."""
        return int(self._model.n_averaged)

    @property
    def networks(self) -> tuple[Trainee, LearningSignalGenerator]:
        """Networks holding the averaged weights (updated in place)."""
        return self._model.module["trainee"], self._model.module["lsg"]

    def update(self) -> None:
        """Average in the networks' weights as they are now."""
        self._model.update_parameters(self._source)

    def state_dict(self, *, relative_bf16: bool) -> dict[str, Any]:
        """What a checkpoint keeps; ``relative_bf16``: the offset from the weights, in bfloat16."""
        saved: dict[str, Any] = {"iterations": self.iterations, "relative": relative_bf16}
        for part in PARTS:
            weights = self._model.module[part].state_dict()
            if relative_bf16:
                iterate = self._source[part].state_dict()
                weights = {k: (v - iterate[k]).to(torch.bfloat16) for k, v in weights.items()}
            saved[part] = {k: v.detach().clone() for k, v in weights.items()}
        return saved


def averaged(state: dict[str, Any], source: str) -> dict[str, Any]:
    """The checkpoint ``state`` with its weight average as its networks (to bundle them)."""
    if not state.get("average"):
        raise StateError(
            f"{source}: no weight average here (runs keep one with --weight-average-decay > 0)"
        )
    trainee, lsg = networks_from(state)
    average = WeightAverage(trainee, lsg, 0.0, state["average"])  # the decay: no updates here
    networks = {part: n.state_dict() for part, n in zip(PARTS, average.networks, strict=True)}
    return {**state, **networks, "weights": "average", "best_validation": None}
