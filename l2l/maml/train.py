"""Meta-training of the Omniglot CNN with MAML: resumable, seeded, data-parallel.

Every rank draws the same meta-batch from the same seeded sampler and keeps its contiguous
share of the tasks; gradients are averaged over ranks, so P processes apply exactly the update
one process would. A checkpoint holds everything the trajectory depends on (weights, Adam
moments, sampler and weight-transform RNG states, iteration, history), so a run killed at any
moment continues from its last checkpoint as if never stopped. (With 4-bit weights or weight
noise every rank draws the same draws for the shared body; the head's per-task draws are per
rank, so such a data-parallel run is statistically, not bitwise, the same as one process.)
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Annotated, Any

import torch
from pydantic import AfterValidator, BaseModel, Field

from l2l.maml.algorithm import MAML
from l2l.maml.config import TrainConfig
from l2l.maml.quantize import GRID_FIT_QUANTILE, GRID_TOP, quantize_ste
from l2l.models import OmniglotCNN, rescale_conv_channels
from l2l.omniglot.tasks import TaskSampler
from l2l.training import (
    CHECKPOINT_SCHEMA,
    Checkpointer,
    DistributedContext,
    GracefulStop,
    ProgressCallback,
    all_reduce_mean,
    average_gradients,
    check_checkpoint,
    command_history,
    load_checkpoint_file,
    progress_reporter,
    recorded,
    shard,
)
from nmhw.errors import ConfigError, StateError
from nmhw.logs import get_logger

log = get_logger(__name__)

CHECKPOINT_FORMAT = "l2l.maml/1"
VALIDATION_SEED = 10_000
RUNTIME_FIELDS = {"iterations", "val_every", "val_tasks"}
"""Settings that may change on resume: they do not alter the training trajectory."""
SEMANTIC_FIELDS = ("resize", "network")
"""What a network computes beyond its weights: a fresh run from another's weights
(``--init-from``) takes them over, so the weights keep their meaning."""
SCHEDULE_FIELDS = {"meta_lr", "weight_noise"}
"""Settings a resume may change on purpose (a learning-rate step, say): the trajectory changes
from that iteration on, which the checkpoint's command history records."""


def _rows(table: torch.Tensor) -> torch.Tensor:
    if table.dim() != 2 or table.shape[1] != 3:
        raise ValueError(f"rows of (iteration, loss, accuracy), (N, 3), not {tuple(table.shape)}")
    return table


class MamlCheckpoint(BaseModel):
    """What every MAML checkpoint (trained or imported) holds for the commands that read it."""

    model_config = CHECKPOINT_SCHEMA

    config: Annotated[TrainConfig, recorded("bits")]
    commands: list[dict[str, Any] | str]
    iteration: int = Field(ge=0)
    elapsed_s: float = Field(ge=0)
    world_size: int = Field(ge=1)
    model: dict[str, torch.Tensor]
    history: Annotated[torch.Tensor, AfterValidator(_rows)]
    validation: Annotated[torch.Tensor, AfterValidator(_rows)]
    optimizer: dict[str, Any] | None = None
    sampler: torch.Tensor | None = None
    initialized_from: dict[str, Any] | None = None


def require_maml_checkpoint(state: Any, source: str) -> dict[str, Any]:
    """``state`` if it is a checkpoint written by ``l2l maml train`` or ``import``, else a
    one-line error naming what is wrong: every command checks a loaded checkpoint here."""
    if not isinstance(state, dict) or state.get("format") != CHECKPOINT_FORMAT:
        if not isinstance(state, dict):
            found = f"it holds a {type(state).__name__}"
        elif "format" in state:
            found = f"its format is {str(state['format'])[:40]!r}, not {CHECKPOINT_FORMAT!r}"
        else:
            found = "a dict without a 'format' field"
        raise StateError(f"{source}: not a MAML checkpoint written by `l2l maml train` ({found})")
    return check_checkpoint(state, MamlCheckpoint, source)


def read_maml_checkpoint(path: str | os.PathLike[str]) -> dict[str, Any]:
    """The checkpoint at ``path``, checked (:func:`require_maml_checkpoint`)."""
    return require_maml_checkpoint(load_checkpoint_file(path, "l2l maml import"), str(path))


def model_label(config: dict[str, Any]) -> str:
    """How reports name a meta-trained model: bit width, and the weight noise it trained with."""
    noise = config.get("weight_noise", 0.0)
    origin = "authors' " if config.get("imported_from") else ""
    return f"{origin}{config['bits']}-bit" + (f" + noise {noise:g}" if noise else "")


def checkpoint_summary(state: dict[str, Any]) -> dict[str, Any]:
    """What a bundled checkpoint's metadata records (from a :meth:`MetaTrainer.state_dict`)."""
    recent = state["history"][-100:, 1]
    val = state["validation"]
    return {
        "format": state["format"],
        "iterations": int(state["iteration"]),
        "wall_time_s": round(float(state["elapsed_s"]), 1),
        "world_size": int(state["world_size"]),
        "commands": list(state["commands"]),
        "config": dict(state["config"]),
        "initialized_from": state.get("initialized_from"),
        "final_train_loss_last100": round(float(recent.mean()), 4) if len(recent) else None,
        "validation_last": {
            "iteration": int(val[-1, 0]),
            "loss": float(val[-1, 1]),
            "accuracy": float(val[-1, 2]),
        }
        if len(val)
        else None,
    }


class ForwardWeights:
    """What meta-training's forward passes see of the parameters: the study's 4-bit stochastic
    rounding (``bits=4``) and/or Gaussian noise on every weight matrix with σ = ``noise`` × its
    output channel's max|w|, the scale a core maps to g_max, so it stands in for programming
    and read noise (hardware-aware training; gradients pass straight through). Draws come from
    its own generator, so a resumed run draws the same."""

    def __init__(
        self, model: torch.nn.Module, *, bits: int, noise: float, seed: int, device: torch.device
    ) -> None:
        self.bits, self.noise = bits, noise
        self.generator = torch.Generator(device=device).manual_seed(seed)
        self.matrix_dims = {n: p.dim() for n, p in model.named_parameters() if p.dim() >= 2}

    def __call__(self, name: str, w: torch.Tensor) -> torch.Tensor:
        if self.bits == 4:
            w = quantize_ste(w, self.generator)
        dims = self.matrix_dims.get(name)
        if self.noise and dims:
            per_channel = tuple(range(w.dim() - dims + 1, w.dim()))  # all but (tasks,) out
            scale = w.detach().abs().amax(dim=per_channel, keepdim=True)
            draw = torch.randn(w.shape, generator=self.generator, device=w.device, dtype=w.dtype)
            w = w + self.noise * scale * draw
        return w


def build_maml(
    config: TrainConfig, device: torch.device, task_chunk: int | None = None
) -> tuple[MAML, ForwardWeights | None]:
    torch.manual_seed(config.seed)
    model = OmniglotCNN.from_config(config.network, ways=config.ways).to(device)
    forward = None
    if config.bits == 4 or config.weight_noise:
        forward = ForwardWeights(
            model, bits=config.bits, noise=config.weight_noise, seed=config.seed + 1, device=device
        )
    maml = MAML(
        model,
        adapt=config.adapt,
        inner_steps=config.inner_steps,
        inner_lr=config.inner_lr,
        first_order=config.first_order,
        weight_transform=forward,
        task_chunk=task_chunk,
    )
    return maml, forward


class MetaTrainer:
    """Owns model, optimiser, samplers and history; :meth:`run` trains to ``config.iterations``."""

    def __init__(
        self,
        config: TrainConfig,
        train_images: torch.Tensor,
        val_images: torch.Tensor | None = None,
        *,
        device: torch.device | str = "cpu",
        ctx: DistributedContext | None = None,
        checkpointer: Checkpointer | None = None,
        command: str = "",
        task_chunk: int | None = None,
    ) -> None:
        self.config, self.ctx, self.checkpointer = config, ctx or DistributedContext(), checkpointer
        self.command = command
        self.commands = command_history([], 0, command)
        self.device = torch.device(device)
        self.maml, self.forward_weights = build_maml(config, self.device, task_chunk)
        self.model = self.maml.model
        self.optimizer = torch.optim.Adam(self.model.parameters(), lr=config.meta_lr)
        task_shape = {"ways": config.ways, "shots": config.shots, "queries": config.queries}
        self.sampler = TaskSampler(train_images, rotate=True, seed=config.seed, **task_shape)
        self.val_images = val_images
        self.task_shape = task_shape
        self.iteration = 0
        self.elapsed_s = 0.0
        self.history: list[tuple[float, float, float]] = []  # (iteration, loss, accuracy)
        self.validation: list[tuple[float, float, float]] = []
        self.initialized_from: dict[str, Any] | None = None

    # ---- state -------------------------------------------------------------------------------

    def state_dict(self) -> dict[str, Any]:
        return {
            "format": CHECKPOINT_FORMAT,
            "config": self.config.model_dump(),
            "commands": self.commands,
            "iteration": self.iteration,
            "elapsed_s": self.elapsed_s,
            "world_size": self.ctx.world_size,
            "model": {k: v.detach().cpu() for k, v in self.model.state_dict().items()},
            "optimizer": self.optimizer.state_dict(),
            "sampler": self.sampler.state(),
            "weight_rng": self.forward_weights.generator.get_state()
            if self.forward_weights
            else None,
            "history": torch.tensor(self.history, dtype=torch.float64).reshape(-1, 3),
            "validation": torch.tensor(self.validation, dtype=torch.float64).reshape(-1, 3),
            "initialized_from": self.initialized_from,
        }

    def initialize_from(self, state: dict[str, Any], source: str) -> None:
        """Start this fresh run from another run's weights (fine-tuning; optimiser, samplers and
        iteration start anew). A 4-bit run from a float model first lays each conv channel onto
        the 4-bit grid (:func:`~l2l.models.rescale_conv_channels`, which keeps the network's
        function). The source's provenance goes into this run's checkpoints."""
        require_maml_checkpoint(state, source)
        if self.iteration:
            raise StateError("only a fresh run can be initialised from another checkpoint")
        try:
            self.model.load_state_dict(state["model"])
        except RuntimeError as err:
            raise ConfigError(f"{source}: its network does not match this run's: {err}") from err
        if self.config.bits == 4 and state["config"]["bits"] != 4:
            rescale_conv_channels(self.model, limit=GRID_TOP, quantile=GRID_FIT_QUANTILE)
        self.initialized_from = {
            "path": source,
            "model": model_label(state["config"]),
            "iteration": int(state["iteration"]),
            "elapsed_s": float(state["elapsed_s"]),
            "commands": list(state["commands"]),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        require_maml_checkpoint(state, "resumed state")
        if state.get("optimizer") is None or state.get("sampler") is None:
            raise StateError(
                "the checkpoint holds imported weights without training state (optimiser, "
                "samplers), so it cannot be resumed"
            )
        free = RUNTIME_FIELDS | SCHEDULE_FIELDS
        saved_config = TrainConfig.model_validate(state["config"]).model_dump()  # older: defaults
        saved = {k: v for k, v in saved_config.items() if k not in free}
        mine = {k: v for k, v in self.config.model_dump().items() if k not in free}
        if saved != mine:
            diff = {k: (saved.get(k), mine.get(k)) for k in mine if saved.get(k) != mine.get(k)}
            raise ConfigError(
                f"checkpoint was trained with other settings (saved, requested): {diff}"
            )
        self.model.load_state_dict(state["model"])
        self.optimizer.load_state_dict(state["optimizer"])
        for group in self.optimizer.param_groups:  # the saved state carries the old rate
            group["lr"] = self.config.meta_lr
        for name in sorted(SCHEDULE_FIELDS):
            before, now = state["config"].get(name, 0.0), getattr(self.config, name)
            if before != now:
                log.warning(
                    "schedule_changed",
                    setting=name,
                    iteration=int(state["iteration"]),
                    saved=before,
                    now=now,
                )
        self.sampler.set_state(state["sampler"])
        saved_rng = state.get(
            "weight_rng", state.get("quantizer")
        )  # "quantizer": before noise existed
        if self.forward_weights is not None and saved_rng is not None:
            self.forward_weights.generator.set_state(saved_rng)
        self.commands = command_history(state["commands"], int(state["iteration"]), self.command)
        self.iteration = int(state["iteration"])
        self.elapsed_s = float(state["elapsed_s"])
        self.history = [tuple(r) for r in state["history"].tolist()]
        self.validation = [tuple(r) for r in state["validation"].tolist()]
        self.initialized_from = state.get("initialized_from")

    def save(self) -> None:
        if self.checkpointer is not None:
            self.checkpointer.save(self.state_dict())

    # ---- training ----------------------------------------------------------------------------

    def step(self) -> tuple[float, float]:
        """One meta-iteration on this rank's share of a freshly drawn meta-batch."""
        batch = self.sampler.sample(self.config.meta_batch)
        mine = shard(range(self.config.meta_batch), self.ctx)
        batch = batch.shard(mine.start, mine.stop).to(self.device)
        loss, accuracy = self.maml.meta_loss(batch)
        self.optimizer.zero_grad(set_to_none=True)
        loss.backward()
        average_gradients(self.model.parameters(), self.ctx)
        self.optimizer.step()
        self.iteration += 1
        loss_v = all_reduce_mean(float(loss.detach()), self.ctx)
        acc_v = all_reduce_mean(float(accuracy), self.ctx)
        self.history.append((float(self.iteration), loss_v, acc_v))
        return loss_v, acc_v

    def validate(self) -> tuple[float, float]:
        """Query loss/accuracy after adaptation on fixed unrotated tasks of the held-out classes
        (monitoring only; no checkpoint is selected by it). Leaves every training RNG untouched."""
        if self.val_images is None:
            raise ConfigError("no validation images were given")
        sampler = TaskSampler(self.val_images, seed=VALIDATION_SEED, **self.task_shape)
        batch = sampler.sample(self.config.val_tasks).to(self.device)
        saved = self.forward_weights.generator.get_state() if self.forward_weights else None
        params = {n: p.detach() for n, p in self.model.named_parameters()}
        with torch.no_grad():
            logits = self.maml.query_logits(batch, params=params)[-1]
            loss = float(
                torch.nn.functional.cross_entropy(logits.flatten(0, 1), batch.query_y.flatten())
            )
            acc = float((logits.argmax(-1) == batch.query_y).float().mean())
        if self.forward_weights is not None:
            self.forward_weights.generator.set_state(saved)
        self.validation.append((float(self.iteration), loss, acc))
        return loss, acc

    def run(
        self,
        *,
        checkpoint_every_s: float = 300.0,
        on_progress: ProgressCallback | None = None,
        on_iteration: Callable[[MetaTrainer], None] | None = None,
    ) -> None:
        """Train until ``config.iterations``, checkpointing every ``checkpoint_every_s`` seconds
        and at the end; SIGTERM or Ctrl-C stops after the current step and saves
        (:class:`~l2l.training.GracefulStop`). Rank 0 tells ``on_progress`` how far it is;
        ``on_iteration`` runs after each step (tests use it to simulate a kill)."""
        cfg = self.config
        last_save = time.monotonic()
        progress = progress_reporter(on_progress, self.ctx)
        with GracefulStop(self.ctx) as stop:
            progress(self.iteration, cfg.iterations, "")
            while self.iteration < cfg.iterations:
                t0 = time.perf_counter()
                loss, acc = self.step()
                metrics = f"loss {loss:.3f} acc {acc:.3f}"
                if (
                    cfg.val_every
                    and self.val_images is not None
                    and self.iteration % cfg.val_every == 0
                ):
                    v_loss, v_acc = self.validate()
                    metrics += f" | val {v_acc:.3f}"
                    log.info("validation", iteration=self.iteration, loss=v_loss, accuracy=v_acc)
                progress(self.iteration, cfg.iterations, metrics)
                if self.iteration % 50 == 0:
                    log.info("meta_iteration", iteration=self.iteration, loss=loss, accuracy=acc)
                if on_iteration is not None:
                    on_iteration(self)
                self.elapsed_s += time.perf_counter() - t0
                if time.monotonic() - last_save >= checkpoint_every_s:
                    self.save()
                    last_save = time.monotonic()
                if stop.requested():
                    log.warning(
                        "training_stopped",
                        iteration=self.iteration,
                        signal=stop.signal,
                        resume="rerun the same command",
                    )
                    break
        self.save()
