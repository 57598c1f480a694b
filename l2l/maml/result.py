"""The outcome of few-shot adaptation on a backend: accuracy after each on-chip update, the
devices each update re-programmed, the head's weights as read back; as JSON and as text."""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import Any

import torch

from nmhw.deploy import AgeReport
from nmhw.registry import BackendSpec

HISTOGRAM_EDGES = torch.linspace(-1, 1, 6)
"""Five equal bins of the head's weights normalised by their largest magnitude."""


def normalised_histogram(w: torch.Tensor) -> torch.Tensor:
    """The fraction of ``w``'s entries in each bin, ``w`` divided by its largest magnitude."""
    v = (w / w.abs().max().clamp_min(1e-30)).flatten()
    idx = torch.bucketize(v, HISTOGRAM_EDGES[1:-1], right=False)
    return torch.bincount(idx, minlength=len(HISTOGRAM_EDGES) - 1).float() / v.numel()


@dataclass
class EvaluationResult:
    backend: str
    bits: int
    per_task: torch.Tensor  # (steps + 1, tasks) query accuracy
    devices_per_update: list[int]
    histograms: torch.Tensor  # (steps + 1, 5) mean fraction of head weights per bin
    checkpoint: str = ""
    seed: int = 0
    wall_s: float = 0.0
    extra: dict[str, Any] = field(default_factory=dict)

    @property
    def tasks(self) -> int:
        return self.per_task.shape[1]

    @property
    def label(self) -> str:
        """The backend with its options, as ``--backend`` takes it (``pcm:preset=pcmlike``); a
        remote one as the hosted backend and its host (``pcm @ 127.0.0.1:5555``)."""
        spec = BackendSpec(self.backend, self.extra.get("backend_config", {}))
        return spec.label(self.extra.get("computes_on"))

    @property
    def accuracy(self) -> list[float]:
        return self.per_task.mean(dim=1).tolist()

    @property
    def ci95(self) -> list[float]:
        """Half-width of the normal 95 % interval of the mean over tasks."""
        if self.tasks < 2:
            return [float("nan")] * self.per_task.shape[0]
        return (1.96 * self.per_task.std(dim=1) / math.sqrt(self.tasks)).tolist()

    def public(self) -> dict[str, Any]:
        devices = self.devices_per_update
        return {
            "backend": self.backend,
            "label": self.label,
            "bits": self.bits,
            "tasks": self.tasks,
            "steps": list(range(self.per_task.shape[0])),
            "accuracy": self.accuracy,
            "ci95": self.ci95,
            "devices_per_update": round(sum(devices) / len(devices)) if devices else 0,
            "devices_per_update_min": min(devices, default=0),
            "devices_per_update_max": max(devices, default=0),
            "head_weight_histograms": {
                "edges": HISTOGRAM_EDGES.tolist(),
                "fractions": self.histograms.tolist(),
            },
            "checkpoint": self.checkpoint,
            "seed": self.seed,
            "wall_s": round(self.wall_s, 2),
            **self.extra,
        }


def format_result(result: EvaluationResult) -> str:
    """The result as ``l2l maml evaluate`` prints it."""
    model = result.extra.get("model", f"{result.bits}-bit")
    if "rounding" in result.extra:
        model += f", {result.extra['rounding']} rounding"
    drawn = ", drawn as the authors' evaluation draws them" if "draw" in result.extra else ""
    lines = [f"{result.label}, {model} model, {result.tasks} tasks{drawn} ({result.checkpoint})"]
    for step, (a, c) in enumerate(zip(result.accuracy, result.ci95, strict=True)):
        interval = f" ± {100 * c:.2f}" if math.isfinite(c) else ""  # (none over one task)
        lines.append(f"  after {step} update(s): {100 * a:6.2f} %{interval}")
    lines.append(f"  devices re-programmed per update: {result.public()['devices_per_update']}")
    if "age" in result.extra:
        lines.append(f"  chip: {AgeReport(**result.extra['age']).describe()}")
    return "\n".join(lines)
