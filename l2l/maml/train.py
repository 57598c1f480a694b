"""Meta-training of the Omniglot CNN with MAML: resumable, seeded, data-parallel.

Every rank draws the same meta-batch from the same seeded sampler and keeps its contiguous
share of the tasks; gradients are averaged over ranks, so P processes apply exactly the update
one process would. A checkpoint holds everything the trajectory depends on (weights, Adam
moments, sampler and quantiser RNG states, iteration, history), so a run killed at any moment
continues from its last checkpoint as if never stopped. (With 4-bit weights every rank draws the
same rounding noise for the shared body; the head's per-task noise is drawn per rank, so a
data-parallel 4-bit run is statistically, not bitwise, the same as one process.)
"""

from __future__ import annotations

import time
from collections.abc import Callable
from typing import Any, Literal

import torch
from pydantic import BaseModel, ConfigDict, Field

from l2l.maml.algorithm import MAML
from l2l.maml.quantize import quantize_ste
from l2l.models import OmniglotCNN
from l2l.omniglot.tasks import TaskSampler
from l2l.training import (
    Checkpointer,
    DistributedContext,
    GracefulStop,
    all_reduce_mean,
    average_gradients,
    command_history,
    progress_bar,
    shard,
)
from nmhw.errors import ConfigError, StateError
from nmhw.logs import get_logger

log = get_logger(__name__)

CHECKPOINT_FORMAT = "l2l.maml/1"
VALIDATION_SEED = 10_000
RUNTIME_FIELDS = {"iterations", "val_every", "val_tasks"}
"""Settings that may change on resume: they do not alter the training trajectory."""
SCHEDULE_FIELDS = {"meta_lr"}
"""Settings a resume may change on purpose (a learning-rate step, say): the trajectory changes
from that iteration on, which the checkpoint's command history records."""


class TrainConfig(BaseModel):
    """One meta-training run (defaults: SPEC §3, except where the CLI scales them down)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    bits: Literal[32, 4] = Field(32, description="32: float weights; 4: stochastic 4-bit forward")
    iterations: int = Field(30_000, ge=0)
    meta_batch: int = Field(40, ge=1)
    ways: int = Field(5, ge=2)
    shots: int = Field(5, ge=1)
    queries: int = Field(5, ge=1)
    inner_steps: int = Field(4, ge=0)
    inner_lr: float = Field(0.1, gt=0)
    meta_lr: float = Field(1e-3, gt=0)
    first_order: bool = False
    adapt: str = "head"
    split: Literal["background", "finn"] = "background"
    seed: int = 0
    val_every: int = Field(250, ge=0, description="iterations between validations (0: never)")
    val_tasks: int = Field(100, ge=1)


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
        "final_train_loss_last100": round(float(recent.mean()), 4) if len(recent) else None,
        "validation_last": {
            "iteration": int(val[-1, 0]),
            "loss": float(val[-1, 1]),
            "accuracy": float(val[-1, 2]),
        }
        if len(val)
        else None,
    }


class StochasticQuantizer:
    """4-bit straight-through rounding with its own generator (so its draws can be resumed)."""

    def __init__(self, seed: int, device: torch.device) -> None:
        self.generator = torch.Generator(device=device).manual_seed(seed)

    def __call__(self, w: torch.Tensor) -> torch.Tensor:
        return quantize_ste(w, self.generator)


def build_maml(
    config: TrainConfig, device: torch.device, task_chunk: int | None = None
) -> tuple[MAML, StochasticQuantizer | None]:
    torch.manual_seed(config.seed)
    model = OmniglotCNN(ways=config.ways).to(device)
    quantizer = StochasticQuantizer(config.seed + 1, device) if config.bits == 4 else None
    maml = MAML(
        model,
        adapt=config.adapt,
        inner_steps=config.inner_steps,
        inner_lr=config.inner_lr,
        first_order=config.first_order,
        weight_transform=quantizer,
        task_chunk=task_chunk,
    )
    return maml, quantizer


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
        self.maml, self.quantizer = build_maml(config, self.device, task_chunk)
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
            "quantizer": self.quantizer.generator.get_state() if self.quantizer else None,
            "history": torch.tensor(self.history, dtype=torch.float64).reshape(-1, 3),
            "validation": torch.tensor(self.validation, dtype=torch.float64).reshape(-1, 3),
        }

    def load_state_dict(self, state: dict[str, Any]) -> None:
        if state.get("format") != CHECKPOINT_FORMAT:
            raise StateError(f"not a MAML checkpoint (format {state.get('format')!r})")
        free = RUNTIME_FIELDS | SCHEDULE_FIELDS
        saved = {k: v for k, v in state["config"].items() if k not in free}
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
        if state["config"]["meta_lr"] != self.config.meta_lr:
            log.warning("meta_lr_changed", iteration=int(state["iteration"]),
                        saved=state["config"]["meta_lr"], now=self.config.meta_lr)
        self.sampler.set_state(state["sampler"])
        if self.quantizer is not None:
            self.quantizer.generator.set_state(state["quantizer"])
        self.commands = command_history(state["commands"], int(state["iteration"]), self.command)
        self.iteration = int(state["iteration"])
        self.elapsed_s = float(state["elapsed_s"])
        self.history = [tuple(r) for r in state["history"].tolist()]
        self.validation = [tuple(r) for r in state["validation"].tolist()]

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
        saved = self.quantizer.generator.get_state() if self.quantizer else None
        params = {n: p.detach() for n, p in self.model.named_parameters()}
        with torch.no_grad():
            logits = self.maml.query_logits(batch, params=params)[-1]
            loss = float(
                torch.nn.functional.cross_entropy(logits.flatten(0, 1), batch.query_y.flatten())
            )
            acc = float((logits.argmax(-1) == batch.query_y).float().mean())
        if self.quantizer is not None:
            self.quantizer.generator.set_state(saved)
        self.validation.append((float(self.iteration), loss, acc))
        return loss, acc

    def run(
        self,
        *,
        checkpoint_every_s: float = 300.0,
        progress: bool = True,
        on_iteration: Callable[[MetaTrainer], None] | None = None,
    ) -> None:
        """Train until ``config.iterations``, checkpointing every ``checkpoint_every_s`` seconds
        and at the end; SIGTERM or Ctrl-C stops after the current step and saves
        (:class:`~l2l.training.GracefulStop`). ``on_iteration`` runs after each step (tests use it
        to simulate a kill)."""
        cfg = self.config
        last_save = time.monotonic()
        with progress_bar(self.ctx, enabled=progress) as bar, GracefulStop(self.ctx) as stop:
            task = bar.add_task(
                f"maml {cfg.bits}-bit", total=cfg.iterations, completed=self.iteration, metrics=""
            )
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
                bar.update(task, completed=self.iteration, metrics=metrics)
                if self.iteration % 50 == 0:
                    log.info("meta_iteration", iteration=self.iteration, loss=loss, accuracy=acc)
                if on_iteration is not None:
                    on_iteration(self)
                self.elapsed_s += time.perf_counter() - t0
                if time.monotonic() - last_save >= checkpoint_every_s:
                    self.save()
                    last_save = time.monotonic()
                if stop.requested():
                    log.warning("training_stopped", iteration=self.iteration, signal=stop.signal,
                                resume="rerun the same command")
                    break
        self.save()
