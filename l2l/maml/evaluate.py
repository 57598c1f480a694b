"""Few-shot adaptation on a backend, reached only through the deployment API (``nmhw.deploy``).

The meta-trained network is deployed once. For each test task the meta-learned head is
programmed, then ``n`` on-chip updates follow, each on the whole support set:

    hardware forward → h (max-pooled features), f = softmax(head logits)
    Δθ_lk = α/B Σ_b (y_bl − f_bl) h_bk        (the delta rule = one SGD step on the mean
                                               cross-entropy, exactly the meta-training inner loop)
    re-program only the head's cells

and query accuracy is measured on the hardware after steps 0 … n. The host keeps the float
head; a 4-bit-trained model programs its 4-bit rounding: a fresh stochastic draw, as during
meta-training, or (``rounding="nearest"``) the nearest level.
"""

from __future__ import annotations

import copy
import os
import time
from dataclasses import dataclass
from importlib import resources
from pathlib import Path
from typing import Any

import torch
from torch import nn

from l2l.maml.algorithm import head_residual
from l2l.maml.quantize import ROUNDINGS, nearest_round_4bit, stochastic_round_4bit
from l2l.maml.result import HISTOGRAM_EDGES, EvaluationResult, normalised_histogram
from l2l.maml.train import TrainConfig, model_label, read_maml_checkpoint
from l2l.models import OmniglotCNN
from l2l.omniglot.data import Resize, load_omniglot, split_classes
from l2l.omniglot.tasks import TaskBatch, TaskSampler
from l2l.training import load_weights
from nmhw.constants import DEFAULT_CORES, SEED_LIMIT
from nmhw.deploy import deploy
from nmhw.errors import ConfigError
from nmhw.logs import get_logger
from nmhw.registry import BackendSpec

log = get_logger(__name__)

HEAD = "head"
TEST_WAYS = 5
"""Classes per test task (SPEC §3), whatever a checkpoint was trained on."""
CALIBRATION_SEED = 20_000


HEADS = ("fresh", "aged")
"""The head's cells when read: fresh from programming (the protocol), or as old as the body."""
BATCH_NORMS = ("task", "frozen")
"""Batch norm's statistics: each batch's own (the model as trained), or measured once."""

BUNDLED_MODELS = ("32bit-noise", "32bit", "4bit-noise", "4bit")
"""The meta-trained models shipped in ``l2l/checkpoints`` as ``maml_<name>.pt``. The first, the
default, is the 32-bit model fine-tuned with weight noise (``l2l maml train --weight-noise``):
the one that holds up best on ``pcm``."""


def bundled_checkpoint(model: str = BUNDLED_MODELS[0]) -> Path:
    """The checkpoint of one of the :data:`BUNDLED_MODELS`."""
    if model not in BUNDLED_MODELS:
        raise ConfigError(
            f"no bundled MAML model {model!r}; choose one of {', '.join(BUNDLED_MODELS)}"
        )
    return Path(str(resources.files("l2l") / "checkpoints" / f"maml_{model}.pt"))


@dataclass(frozen=True)
class MetaTrained:
    model: OmniglotCNN
    config: dict[str, Any]
    path: Path
    iteration: int


def load_meta_trained(path: str | os.PathLike[str] | None = None) -> MetaTrained:
    """The network and settings stored in a ``l2l maml train`` (or ``import``) checkpoint; the
    settings with every field, older checkpoints' missing ones at their defaults."""
    path = Path(path) if path is not None else bundled_checkpoint()
    state = read_maml_checkpoint(path)
    config = TrainConfig.model_validate(state["config"])
    model = OmniglotCNN.from_config(config.network, ways=config.ways)
    load_weights(model, state["model"], f"{path}: its weights do not fit its config's network")
    return MetaTrained(model.eval(), config.model_dump(), path, int(state["iteration"]))


def delta_rule(
    weight: torch.Tensor, h: torch.Tensor, f: torch.Tensor, labels: torch.Tensor, lr: float
) -> torch.Tensor:
    """θ + α/B (Y − F)ᵀ H: one SGD step on the batch-mean cross-entropy of a bias-free linear
    head, computed from the hardware's features ``h`` (B, in) and softmax outputs ``f`` (B, out)."""
    return weight - lr * head_residual(f, labels).T @ h


class _Head:
    """Where the head is programmed and run: on the chip, beside the body (its cells fresh at
    every programming), or (:meth:`aged`) on a one-core chip of its own that sits ``drift_s``
    after each programming, so every head is read as old as the body: the ablation that
    removes the fresh head. ``close`` closes both chips."""

    def __init__(
        self, chip: Any, head_chip: Any = None, drift_s: float = 0.0, correct: bool = True
    ) -> None:
        self.chip, self.head_chip, self.drift_s, self.correct = chip, head_chip, drift_s, correct

    @classmethod
    def aged(cls, chip, layer, features, seed, drift_s, correct, backend, backend_config) -> _Head:
        """``layer``: the software head to deploy; ``features``: the body's, for its ranges."""
        head_chip = deploy(
            nn.Sequential(copy.deepcopy(layer)),
            backend=backend,
            cores=1,
            seed=seed,
            calibration=features,
            backend_config=backend_config,
        )
        return cls(chip, head_chip, drift_s, correct)

    def program(self, weight: torch.Tensor) -> int:
        """Program ``weight``; the devices it wrote."""
        if self.head_chip is None:
            return self.chip.program_weights(HEAD, weight).devices_programmed
        devices = self.head_chip.program_weights("0", weight).devices_programmed
        self.head_chip.age(self.drift_s, correct=self.correct)
        return devices

    def __call__(self, h: torch.Tensor) -> torch.Tensor:
        if self.head_chip is None:
            return self.chip.model.get_submodule(HEAD)(h)
        return self.head_chip.model(h)

    def read(self) -> torch.Tensor:
        if self.head_chip is None:
            return self.chip.read_weights(HEAD)
        return self.head_chip.read_weights("0")

    def close(self) -> None:
        self.chip.close()
        if self.head_chip is not None:
            self.head_chip.close()


def freeze_batch_norm(model: nn.Module, batch: torch.Tensor) -> None:
    """Make every batch norm of ``model`` normalise with the statistics of ``batch``, measured
    now, instead of each batch's own: what the network is without per-task statistics, which
    absorb a per-channel scale and offset (drift's) in every task."""
    norms = [m for m in model.modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    for m in norms:
        m.register_buffer("running_mean", torch.zeros(m.num_features))
        m.register_buffer("running_var", torch.ones(m.num_features))
        m.register_buffer("num_batches_tracked", torch.tensor(0))
        m.track_running_stats, m.momentum = True, None  # cumulative: exactly this batch's
        m.train()
    model(batch)
    for m in norms:
        m.eval()


def evaluate_on_backend(
    model: nn.Module,
    tasks: TaskBatch,
    *,
    backend: str,
    inner_steps: int = 4,
    inner_lr: float = 0.1,
    bits: int = 32,
    seed: int = 0,
    cores: int | None = None,
    backend_config: dict[str, Any] | None = None,
    calibration: torch.Tensor | None = None,
    rounding: str = "stochastic",
    drift_s: float = 0.0,
    drift_correct: bool = True,
    batch_norm: str = "task",
    head: str = "fresh",
) -> EvaluationResult:
    """Deploy ``model`` on ``backend`` and adapt its head on every task of ``tasks`` on-chip.

    The deployed chip first sits for ``drift_s`` seconds and is drift-corrected unless
    ``drift_correct`` is False (``DeployedChip.age``); each task then re-programs only the
    head's changed cells, so the body stays as aged. A 4-bit model's weights are programmed on
    the 4-bit grid by ``rounding`` (``ROUNDINGS``): a fresh stochastic draw at every
    programming, as in meta-training, or the nearest level; the delta rule always updates the
    unrounded head.

    Two ablations: ``batch_norm="frozen"`` normalises with the statistics of ``calibration``
    measured once on the fresh chip (:func:`freeze_batch_norm`) instead of each batch's own;
    ``head="aged"`` reads every head it programs ``drift_s`` later (:class:`_Head`)."""
    if rounding not in ROUNDINGS:
        raise ValueError(f"rounding must be one of {ROUNDINGS}, got {rounding!r}")
    if batch_norm not in BATCH_NORMS:
        raise ValueError(f"batch_norm must be one of {BATCH_NORMS}, got {batch_norm!r}")
    if head not in HEADS:
        raise ValueError(f"head must be one of {HEADS}, got {head!r}")
    if (batch_norm == "frozen" or head == "aged") and calibration is None:
        raise ValueError("the ablations need a calibration batch (statistics, the head's ranges)")
    start = time.perf_counter()
    generator = torch.Generator().manual_seed(seed)

    def stored(w: torch.Tensor) -> torch.Tensor:
        if bits != 4:
            return w
        return (
            stochastic_round_4bit(w, generator)
            if rounding == "stochastic"
            else nearest_round_4bit(w)
        )

    deployed = copy.deepcopy(model)
    with torch.no_grad():
        for p in deployed.parameters():
            p.copy_(stored(p))
    chip = deploy(
        deployed,
        backend=backend,
        cores=cores or DEFAULT_CORES,
        seed=seed,
        calibration=calibration,
        backend_config=backend_config or {},
    )
    computes_on = chip.cores[0].describe().backend  # a remote core names the hosted backend
    on_chip = _Head(chip)
    try:
        with torch.no_grad():
            if batch_norm == "frozen":
                freeze_batch_norm(chip.model, calibration)
            if head == "aged":
                features = chip.model.embed(calibration)
                on_chip = _Head.aged(
                    chip,
                    deployed.get_submodule(HEAD),
                    features,
                    (seed + 1)
                    % SEED_LIMIT,  # a seed of its own, a valid one for the largest seed too
                    drift_s,
                    drift_correct,
                    backend,
                    backend_config or {},
                )
        age = chip.age(drift_s, correct=drift_correct)
    except BaseException:
        on_chip.close()
        raise
    meta_head = model.get_submodule(HEAD).weight.detach().clone()
    accuracy = torch.zeros(inner_steps + 1, tasks.tasks)
    histograms = torch.zeros(inner_steps + 1, len(HISTOGRAM_EDGES) - 1)
    devices: list[int] = []
    try:
        with torch.no_grad():
            for t in range(tasks.tasks):
                weight = meta_head.clone()
                on_chip.program(stored(weight))
                for step in range(inner_steps + 1):
                    if step:
                        h = chip.model.embed(tasks.support_x[t])
                        f = torch.softmax(on_chip(h), dim=1)
                        weight = delta_rule(weight, h, f, tasks.support_y[t], inner_lr)
                        devices.append(on_chip.program(stored(weight)))
                    logits = on_chip(chip.model.embed(tasks.query_x[t]))
                    accuracy[step, t] = (logits.argmax(1) == tasks.query_y[t]).float().mean()
                    histograms[step] += normalised_histogram(on_chip.read()) / tasks.tasks
    finally:
        on_chip.close()
    result = EvaluationResult(backend, bits, accuracy, devices, histograms, seed=seed)
    result.extra["computes_on"] = computes_on
    result.extra["age"] = age.model_dump()
    if batch_norm != "task":
        result.extra["batch_norm"] = batch_norm
    if head != "fresh":
        result.extra["head"] = head
    if bits == 4:
        result.extra["rounding"] = rounding
    result.wall_s = time.perf_counter() - start
    log.info("maml_evaluated", backend=backend, tasks=tasks.tasks, accuracy=result.accuracy)
    return result


def omniglot_test_tasks(
    tasks: int,
    *,
    seed: int = 0,
    split: str = "background",
    data_dir: str | os.PathLike[str] | None = None,
    resize: Resize = "pil-bilinear",
    draw: str = "distinct",
) -> tuple[TaskBatch, torch.Tensor]:
    """``tasks`` unrotated ``TEST_WAYS``-way 5-shot tasks of the test alphabets, drawn by
    ``draw`` (``omniglot.tasks.DRAWS``), and a calibration batch of training-split images
    (100, 1, 28, 28)."""
    train, test = split_classes(load_omniglot(data_dir, resize=resize), split)
    batch = TaskSampler(test, ways=TEST_WAYS, seed=seed, draw=draw).sample(tasks)
    calibration = TaskSampler(train, seed=CALIBRATION_SEED).sample(4).support_x.flatten(0, 1)
    return batch, calibration


def evaluate_checkpoint(
    checkpoint: str | os.PathLike[str] | None = None,
    *,
    backend: str = "ideal",
    tasks: int = 100,
    seed: int = 0,
    cores: int | None = None,
    backend_config: dict[str, Any] | None = None,
    data_dir: str | os.PathLike[str] | None = None,
    rounding: str = "stochastic",
    draw: str = "distinct",
    drift_s: float = 0.0,
    drift_correct: bool = True,
    batch_norm: str = "task",
    head: str = "fresh",
) -> EvaluationResult:
    """``l2l maml evaluate``: a checkpoint (default: the bundled 32bit-noise model) on ``backend``
    (a name or spec such as ``"pcm:preset=pcmlike"``, as :func:`l2l.eprop.evaluate` takes it;
    ``backend_config`` adds options), on a chip aged ``drift_s`` seconds (see
    :func:`evaluate_on_backend`); ``draw="authors"`` draws the test tasks as the authors'
    evaluation does."""
    backend, options = BackendSpec.parse(backend)
    backend_config = {**options, **(backend_config or {})}
    meta = load_meta_trained(checkpoint)
    if meta.config["ways"] != TEST_WAYS:
        raise ConfigError(
            f"{meta.path} was meta-trained on {meta.config['ways']}-way tasks; the test draws "
            f"{TEST_WAYS}-way ones (SPEC §3): evaluate a checkpoint trained with --ways {TEST_WAYS}"
        )
    batch, calibration = omniglot_test_tasks(
        tasks,
        seed=seed,
        split=meta.config["split"],
        data_dir=data_dir,
        resize=meta.config["resize"],
        draw=draw,
    )
    result = evaluate_on_backend(
        meta.model,
        batch,
        backend=backend,
        inner_steps=meta.config["inner_steps"],
        inner_lr=meta.config["inner_lr"],
        bits=meta.config["bits"],
        seed=seed,
        cores=cores,
        backend_config=backend_config,
        calibration=calibration,
        rounding=rounding,
        drift_s=drift_s,
        drift_correct=drift_correct,
        batch_norm=batch_norm,
        head=head,
    )
    result.checkpoint = str(meta.path)
    result.extra["model"] = model_label(meta.config)
    result.extra["meta_iterations"] = meta.iteration
    if draw != "distinct":
        result.extra["draw"] = draw
    if meta.config["imported_from"]:
        result.extra["imported_from"] = meta.config["imported_from"]
    if backend_config:
        result.extra["backend_config"] = dict(backend_config)
    return result
