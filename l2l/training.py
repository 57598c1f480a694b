"""Meta-training plumbing shared by MAML and e-prop.

* Data parallelism with ``torch.distributed`` (launch with ``torchrun``): each rank takes its share
  of the meta-batch, and gradients are all-reduced so every rank applies the identical update —
  the same update one process would make on the whole meta-batch.
* Resumable checkpoints written atomically (``nmhw.io``): a run killed at any moment restarts
  from the last complete checkpoint, RNG states included, so it continues exactly. Each
  algorithm's checkpoint has a schema, checked once on loading (:func:`check_checkpoint`).
* Progress told to a callback on rank 0 only (``l2l.cli.progress`` draws it as a bar).
* A graceful stop: SIGTERM (a scheduler's pre-emption, ``kill``) or a first Ctrl-C ends the run
  after the current iteration with a checkpoint, so no work since the last one is lost.
"""

from __future__ import annotations

import os
import signal
import threading
from collections.abc import Callable, Iterable, Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, TypeVar

import torch
import torch.distributed as dist
from pydantic import BaseModel, BeforeValidator, ConfigDict, ValidationError

from nmhw.errors import PickleRefused, StateError, validation_summary
from nmhw.io import check_writable, load_state, remove_orphans, save_state
from nmhw.logs import get_logger

log = get_logger(__name__)
T = TypeVar("T")

ProgressCallback = Callable[[int, int, str], None]
"""Told a training loop's progress: iterations done, iterations in all, and the latest metrics
as one line; called once before the first iteration (no metrics yet) and after each."""


@dataclass(frozen=True)
class DistributedContext:
    rank: int = 0
    world_size: int = 1
    device: torch.device = field(
        default_factory=lambda: torch.device("cpu")
    )  # collectives run on it

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def enabled(self) -> bool:
        return self.world_size > 1


SINGLE_PROCESS = DistributedContext()
"""The context of a run without torch.distributed: rank 0 of 1, collectives on the CPU."""


def init_distributed(device: str | torch.device) -> DistributedContext:
    """Join the process group that ``torchrun`` describes in the environment (gloo on CPU, NCCL
    on CUDA); a plain single-process run gets a context of one. A bare ``cuda`` becomes this
    rank's GPU (``cuda:LOCAL_RANK``), so the ranks of one machine do not share a GPU."""
    device = torch.device(device)
    world_size = int(os.environ.get("WORLD_SIZE", "1"))
    if world_size <= 1:
        return DistributedContext(device=device)
    if not dist.is_initialized():
        dist.init_process_group("nccl" if device.type == "cuda" else "gloo")
    rank = dist.get_rank()
    if device.type == "cuda" and device.index is None:
        device = torch.device(
            "cuda", int(os.environ.get("LOCAL_RANK", rank)) % torch.cuda.device_count()
        )
        torch.cuda.set_device(device)
    return DistributedContext(rank=rank, world_size=dist.get_world_size(), device=device)


def shard(items: Sequence[T], ctx: DistributedContext) -> Sequence[T]:
    """This rank's contiguous share of a meta-batch (the meta-batch must divide evenly)."""
    if len(items) % ctx.world_size:
        raise ValueError(
            f"meta-batch of {len(items)} does not split evenly over {ctx.world_size} processes; "
            "choose a meta-batch that is a multiple of the process count"
        )
    per = len(items) // ctx.world_size
    return items[ctx.rank * per : (ctx.rank + 1) * per]


def average_gradients(params: Iterable[torch.nn.Parameter], ctx: DistributedContext) -> None:
    """Average ``.grad`` over ranks in place (each rank's grad is the mean over its share)."""
    if not ctx.enabled:
        return
    grads = [p.grad for p in params if p.grad is not None]
    flat = torch.cat([g.reshape(-1) for g in grads])
    dist.all_reduce(flat, op=dist.ReduceOp.SUM)
    flat /= ctx.world_size
    offset = 0
    for g in grads:
        g.copy_(flat[offset : offset + g.numel()].view_as(g))
        offset += g.numel()


def all_reduce_mean(value: float, ctx: DistributedContext) -> float:
    """The mean of a scalar metric over ranks."""
    if not ctx.enabled:
        return value
    t = torch.tensor([value], dtype=torch.float64, device=ctx.device)  # NCCL reduces only on GPUs
    dist.all_reduce(t, op=dist.ReduceOp.SUM)
    return float(t) / ctx.world_size


def command_history(previous: Sequence[Any], iteration: int, command: str) -> list[dict[str, Any]]:
    """The commands that trained a state, each with the iteration it started at; a resume with
    other settings (a lower learning rate, say) adds an entry, so the provenance stays complete.
    Entries of older checkpoints (bare strings) are kept with an unknown start."""
    history = [
        c if isinstance(c, dict) else {"iteration": None, "command": str(c)} for c in previous
    ]
    if command and (not history or history[-1]["command"] != command):
        history.append({"iteration": iteration, "command": command})
    return history


def format_command(entry: dict[str, Any]) -> str:
    """One history entry as Markdown: the command, and where it took over."""
    start = "" if entry["iteration"] in (None, 0) else f" (from iteration {entry['iteration']:,})"
    return f"`{entry['command']}`{start}"


CHECKPOINT_SCHEMA = ConfigDict(extra="allow", arbitrary_types_allowed=True)
"""The config of a checkpoint's schema: the fields its commands read are checked (tensors by
type), the others are kept as they are."""


def check_checkpoint(state: dict[str, Any], schema: type[BaseModel], source: str) -> dict[str, Any]:
    """``state`` once ``schema`` accepts it: a file with the right format tag but damaged or
    foreign contents stops here in one line naming the fields, not deep inside a command."""
    try:
        schema.model_validate(state)
    except ValidationError as exc:
        raise StateError(f"{source}: a damaged checkpoint ({validation_summary(exc)})") from None
    return state


def load_weights(module: torch.nn.Module, weights: Any, what: str) -> None:
    """``module.load_state_dict(weights)``; weights of another shape are one ``StateError`` line
    (``what`` says whose), not torch's multi-line ``RuntimeError``."""
    try:
        module.load_state_dict(weights)
    except RuntimeError as exc:  # "Error(s) in loading state_dict for X:" then one line each
        lines = [line.strip() for line in str(exc).strip().splitlines()]
        detail = "; ".join(lines[1:] or lines)
        raise StateError(f"{what} ({detail[:400]})") from None


def recorded(*keys: str) -> BeforeValidator:
    """For a checkpoint's config: every run wrote these ``keys``, and the config model's
    defaults must not stand in for them when a file lacks them."""

    def check(config: Any) -> Any:
        missing = [k for k in keys if k not in config] if isinstance(config, dict) else []
        if missing:
            raise ValueError(f"no {', '.join(missing)}")
        return config

    return BeforeValidator(check)


def load_checkpoint_file(path: str | os.PathLike[str], importer: str) -> Any:
    """:func:`nmhw.io.load_state`, naming ``importer`` (the command that reads the authors'
    released pickles) when the file is a pickle nmhw refuses."""
    try:
        return load_state(path)
    except PickleRefused as exc:
        raise StateError(f"{exc}; the authors' released pickles are read by `{importer}`") from None


class Checkpointer:
    """Atomic, resumable training checkpoints at one path (only rank 0 writes)."""

    def __init__(
        self, path: str | os.PathLike[str], ctx: DistributedContext = SINGLE_PROCESS
    ) -> None:
        self.path = Path(path)
        self.ctx = ctx
        if self.path.is_dir():  # the run folder fixes the name: a file name cannot be the fix
            raise StateError(
                f"{self.path} is a directory where the run's checkpoint goes; move it away or "
                "give another run folder"
            )
        if ctx.is_main:  # a run that could not save must not start: it would lose its work
            check_writable(self.path, "the checkpoint")
        if ctx.is_main and (orphans := remove_orphans(self.path)):  # from a run killed mid-write
            log.info("orphan_temp_files_removed", files=[str(o) for o in orphans])

    def exists(self) -> bool:
        return self.path.is_file()

    def save(self, state: dict[str, Any]) -> None:
        if self.ctx.is_main:
            save_state(state, self.path)
            log.info("checkpoint_saved", path=str(self.path), iteration=state.get("iteration"))

    def load(self) -> dict[str, Any]:
        return load_state(self.path)


class GracefulStop:
    """While active, SIGTERM and the first Ctrl-C only ask the loop to stop (a second Ctrl-C
    interrupts at once); :meth:`requested` is agreed over ranks, so all of them stop together."""

    SIGNALS = (signal.SIGTERM, signal.SIGINT)

    def __init__(self, ctx: DistributedContext = SINGLE_PROCESS) -> None:
        self.ctx = ctx
        self.signal: str | None = None
        self._previous: dict[int, Any] = {}

    def _handle(self, signum: int, frame: Any) -> None:
        if self.signal is not None and signum == signal.SIGINT:
            raise KeyboardInterrupt
        self.signal = signal.Signals(signum).name
        log.warning(
            "stop_requested",
            signal=self.signal,
            action="finishing the iteration, then saving a checkpoint",
        )

    def __enter__(self) -> GracefulStop:
        if threading.current_thread() is threading.main_thread():  # handlers can only be set there
            self._previous = {s: signal.signal(s, self._handle) for s in self.SIGNALS}
        return self

    def __exit__(self, *exc: object) -> None:
        for s, handler in self._previous.items():
            signal.signal(s, handler)
        self._previous = {}

    def requested(self) -> bool:
        flag = self.signal is not None
        if not self.ctx.enabled:
            return flag
        t = torch.tensor([float(flag)], device=self.ctx.device)
        dist.all_reduce(t, op=dist.ReduceOp.MAX)
        return bool(t.item())


def progress_reporter(
    callback: ProgressCallback | None, ctx: DistributedContext = SINGLE_PROCESS
) -> ProgressCallback:
    """``callback`` on rank 0; elsewhere, or without one, a callback that does nothing."""
    if callback is None or not ctx.is_main:
        return _no_progress
    return callback


def _no_progress(done: int, total: int, metrics: str) -> None:
    pass
