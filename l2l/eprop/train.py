"""Meta-training natural e-prop: Adam on the loss after one update (SPEC §4: lr 1.5e-3, ×0.99
every 500 iterations, mini-batches of trajectories). A rate given on a resume is the rate from
that iteration on, decaying from there; the checkpoint and the history record the rate in use.

Runs resume exactly from the last atomic checkpoint in the run directory (networks, Adam, the
task RNG, the weight average; bitwise unless Adam's moments are saved in bf16); ``torchrun``
splits each mini-batch over processes and averages gradients.
"""

from __future__ import annotations

import os
import time
from dataclasses import replace
from pathlib import Path
from typing import Any

import torch

from l2l.eprop.averaging import WeightAverage
from l2l.eprop.checkpoint import (
    FORMAT,
    VALIDATION_PREFIX,
    bundle,
    commands_of,
    networks_from,
    read_checkpoint,
    stored,
)
from l2l.eprop.config import TrainConfig
from l2l.eprop.evaluate import validation_scores
from l2l.eprop.natural_eprop import meta_loss, run_episode
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.task import TaskBatch, TaskConfig, sample_tasks
from l2l.provenance import ImportedWeights
from l2l.training import (
    Checkpointer,
    GracefulStop,
    ProgressCallback,
    all_reduce_mean,
    average_gradients,
    command_history,
    init_distributed,
    progress_reporter,
    shard,
)
from nmhw.errors import ConfigError
from nmhw.io import remove_orphans
from nmhw.logs import get_logger
from nmhw.precision import native_bf16

log = get_logger(__name__)

HISTORY_EVERY = 10
"""Iterations averaged into one point of the loss history."""
VALIDATION_SEED = 10_000
"""Draws the validation targets: apart from the targets that ``l2l eprop evaluate`` and the
report test on (1234) and from the training stream (the run's seed + 1, unless that seed is
9,999). Validation time is not counted in the run's wall time."""


def _initial_state(config: TrainConfig) -> dict[str, Any]:
    g = torch.Generator().manual_seed(config.seed)
    trainee = Trainee(g)
    return untrained_state(
        trainee, LearningSignalGenerator(g, readout_init=config.lsg_readout_init)
    )


def untrained_state(trainee: Trainee, lsg: LearningSignalGenerator) -> dict[str, Any]:
    """A run's state before its first iteration, around the given networks."""
    return {
        "trainee": trainee.state_dict(),
        "lsg": lsg.state_dict(),
        "optimizer": None,
        "iteration": 0,
        "wall_time_s": 0.0,
        "history": {},
        "task_rng": None,
    }


def _lr_anchor(config: TrainConfig, state: dict[str, Any], iteration: int) -> int:
    """Where the rate ``config.lr`` holds when the config leaves it open: a resume at the state's
    own rate keeps its schedule (rerunning a command continues it); a new rate counts from here."""
    previous = state.get("config", {})
    if previous.get("lr") == config.lr and previous.get("lr_from_iteration") is not None:
        return int(previous["lr_from_iteration"])
    return iteration


BEST = "best.pt"
"""The run directory's bundle of the weights with the lowest validation loss so far."""


def _validate(
    networks: dict[str, tuple[Trainee, LearningSignalGenerator]],
    tasks: TaskBatch,
    iteration: int,
    history: dict[str, list[float]],
    clamp_angles: bool,
) -> dict[str, float]:
    """Score each of ``networks`` on the fixed validation targets into ``history`` (``val_*``,
    ``val_average_*``); returns their validation losses."""
    losses = {}
    for weights, (trainee, lsg) in networks.items():
        scores = validation_scores(trainee, lsg, tasks, clamp_angles=clamp_angles)
        prefix = VALIDATION_PREFIX[weights]
        history.setdefault(f"{prefix}iteration", []).append(float(iteration))
        for k, v in scores.items():
            history.setdefault(f"{prefix}{k}", []).append(v)
        rounded = {k: round(v, 5) for k, v in scores.items()}
        log.info(
            "validation", iteration=iteration, weights=weights, trajectories=len(tasks), **rounded
        )
        losses[weights] = scores["loss"]
    return losses


def _check_task(
    state: dict[str, Any], source: str | None, config: TrainConfig, resumed: bool
) -> None:
    """A resumed run keeps the task it trains on (another position code or trial length would
    make its steps a mixture); weights trained from (``init_from``) may move to another."""
    task = state.get("config", {}).get("task")
    if source is None or task is None:
        return
    saved = TaskConfig.model_validate(task).model_dump()
    wanted = config.task.model_dump()
    if saved == wanted:
        return
    diff = {k: (saved[k], wanted[k]) for k in wanted if saved[k] != wanted[k]}
    if resumed:
        raise ConfigError(
            f"{source} trains on other task settings (saved, requested): {diff}; a run keeps its "
            "task: leave the options out to resume, or train another --run-dir with "
            f"--init-from {source}"
        )
    log.warning("task_settings_differ", checkpoint=source, differ=diff)


def train(
    config: TrainConfig,
    run_dir: str | os.PathLike[str],
    *,
    device: str = "cpu",
    init_from: str | os.PathLike[str] | None = None,
    on_progress: ProgressCallback | None = None,
    command: str = "",
    bundle_to: str | os.PathLike[str] | None = None,
) -> dict[str, Any]:
    """Meta-train until ``config.iterations``, resuming from ``run_dir/checkpoint.pt`` if present
    (else from ``init_from``, a checkpoint or bundle); returns the final checkpoint state, and
    writes it as a bundle to ``bundle_to`` too if the run got to the end.
    ``command`` (the command line) goes into the checkpoint's command history; rank 0 tells
    ``on_progress`` how far it is.
    SIGTERM or Ctrl-C stops after the current iteration and saves (see :class:`GracefulStop`)."""
    ctx = init_distributed(device)
    dev = ctx.device
    checkpointer = Checkpointer(Path(run_dir) / "checkpoint.pt", ctx)
    if checkpointer.exists():
        state, source = read_checkpoint(checkpointer.path), str(checkpointer.path)
    elif init_from is not None:
        state, source = read_checkpoint(init_from), str(init_from)
        if state["iteration"] >= config.iterations:
            raise ConfigError(
                f"{init_from} is at iteration {state['iteration']:,} already: give --iterations "
                f"above it to train from there"
            )
    else:
        state, source = _initial_state(config), None
    _check_task(state, source, config, resumed=checkpointer.exists())
    inherited = state.get("config", {}).get("imported_from")
    if config.imported_from is None and inherited is not None:  # fine-tuned released weights
        config = config.model_copy(
            update={"imported_from": ImportedWeights.model_validate(inherited)}
        )
    iteration, wall = int(state["iteration"]), float(state["wall_time_s"])
    if config.lr_from_iteration is None:
        config = config.model_copy(
            update={"lr_from_iteration": _lr_anchor(config, state, iteration)}
        )
    if config.bf16_backward and not native_bf16(dev.type):
        log.warning(
            "bf16_not_native",
            device=str(dev),
            advice="this device has no native bfloat16 matmuls; bf16_backward=False is faster here",
        )
    trainee, lsg = networks_from(state)
    lsg.group = replace(lsg.group, threshold_gradient=config.alif_threshold_gradient)
    trainee.to(dev)
    lsg.to(dev)
    params = list(trainee.parameters()) + list(lsg.parameters())
    optimizer = torch.optim.Adam(params, lr=config.lr_at(iteration), eps=config.adam_eps)
    if state["optimizer"] is not None:
        optimizer.load_state_dict(state["optimizer"])
    task_rng = torch.Generator().manual_seed(config.seed + 1)
    if state["task_rng"] is not None:
        task_rng.set_state(state["task_rng"])
    history: dict[str, list[float]] = {k: list(v) for k, v in state["history"].items()}
    validation = None  # only rank 0, which saves the history, validates
    if config.val_every and ctx.is_main:
        targets = torch.Generator().manual_seed(VALIDATION_SEED)
        validation = sample_tasks(config.val_trajectories, targets, config.task).to(dev)
    first_iteration, first_wall = iteration, wall
    commands = command_history(commands_of(state), iteration, command)
    log.info(
        "training_start",
        iteration=iteration,
        source=source,
        batch=config.batch,
        world=ctx.world_size,
        lr=config.lr_at(iteration),
        lr_from_iteration=config.lr_from_iteration,
    )

    def optimizer_state() -> dict[str, Any]:
        saved = optimizer.state_dict()
        if config.bf16_moments:  # Adam's load_state_dict casts them back to the parameters' dtype
            saved["state"] = {
                k: {
                    name: v.to(torch.bfloat16) if name.startswith("exp_avg") else v
                    for name, v in st.items()
                }
                for k, st in saved["state"].items()
            }
        return saved

    def snapshot(weights: str = "iterate", *, resumable: bool = True) -> dict[str, Any]:
        """The checkpoint; ``weights="average"``: with the average as its networks;
        ``resumable=False``: without Adam's moments and the average (for a bundle)."""
        nets = average.networks if weights == "average" else (trainee, lsg)
        return {
            "format": FORMAT,
            "config": config.model_dump(),
            "command": commands[0]["command"] if commands else "",
            "commands": commands,
            "weights": weights,
            "trainee": nets[0].state_dict(),
            "lsg": nets[1].state_dict(),
            "optimizer": optimizer_state() if resumable else None,
            "iteration": iteration,
            "wall_time_s": wall,
            "lr": optimizer.param_groups[0]["lr"],
            "history": history,
            "task_rng": task_rng.get_state(),
            "world_size": ctx.world_size,
            "history_pending": pending,
            "best_validation": best,
            "average": (
                average.state_dict(relative_bf16=config.bf16_moments)
                if average and resumable
                else None
            ),
        }

    # Metrics not yet averaged into the history travel with the checkpoint: a resume is exact.
    pending = {k: list(v) for k, v in state.get("history_pending", {}).items()}
    best = state.get("best_validation")
    average = None  # only rank 0, which saves it, averages
    if config.weight_average_decay and ctx.is_main:
        average = WeightAverage(trainee, lsg, config.weight_average_decay, state.get("average"))
    if ctx.is_main and (orphans := remove_orphans(Path(run_dir) / BEST)):
        log.info("orphan_temp_files_removed", files=[str(o) for o in orphans])
    last_save = time.monotonic()
    progress = progress_reporter(on_progress, ctx)
    with GracefulStop(ctx) as stop:
        progress(iteration, config.iterations, "")
        while iteration < config.iterations:
            start = time.perf_counter()
            for group in optimizer.param_groups:
                group["lr"] = config.lr_at(iteration)
            tasks = sample_tasks(config.batch, task_rng, config.task)
            mine = shard(range(config.batch), ctx)
            tasks = tasks.select(slice(mine.start, mine.stop)).to(dev)
            optimizer.zero_grad(set_to_none=True)
            episode = run_episode(trainee, lsg, tasks, bf16_backward=config.bf16_backward)
            loss, metrics = meta_loss(episode, tasks, clamp_angles=config.clamp_angles_in_loss)
            metrics["lr"] = optimizer.param_groups[0]["lr"]
            loss.backward()
            average_gradients(params, ctx)
            optimizer.step()
            if average is not None:
                average.update()
            iteration += 1
            wall += time.perf_counter() - start
            for k, v in metrics.items():
                pending.setdefault(k, []).append(all_reduce_mean(v, ctx))
            if iteration % HISTORY_EVERY == 0 or iteration == config.iterations:
                history.setdefault("iteration", []).append(float(iteration))
                for k, v in pending.items():
                    history.setdefault(k, []).append(sum(v) / len(v))
                log.info(
                    "iteration",
                    iteration=iteration,
                    **{k: round(history[k][-1], 5) for k in pending},
                )
                pending = {}
            if validation is not None and (
                iteration % config.val_every == 0 or iteration == config.iterations
            ):
                networks = {"iterate": (trainee, lsg)}
                if average is not None:
                    networks["average"] = average.networks
                losses = _validate(
                    networks, validation, iteration, history, config.clamp_angles_in_loss
                )
                weights = min(losses, key=losses.__getitem__)
                if best is None or losses[weights] < best["loss"]:  # chosen on validation
                    best = {"iteration": float(iteration), "loss": losses[weights]}
                    best["weights"] = weights
                    bundle(snapshot(weights, resumable=False), Path(run_dir) / BEST)
            seconds_per_iteration = (wall - first_wall) / (iteration - first_iteration)
            progress(
                iteration,
                config.iterations,
                f"loss {metrics['loss']:.4f}  "
                f"ω-RMSE {metrics['rmse_base']:.3f}/{metrics['rmse_shoulder']:.3f}  "
                f"{metrics['rmse_cm']:.1f} cm  {seconds_per_iteration:.2f} s/it",
            )
            if time.monotonic() - last_save > config.checkpoint_every_s:
                if ctx.is_main:  # the only rank that writes: the others skip the copy
                    checkpointer.save(stored(snapshot()))
                last_save = time.monotonic()
            if stop.requested():
                log.warning(
                    "training_stopped",
                    iteration=iteration,
                    signal=stop.signal,
                    resume="rerun the same command",
                )
                break
    final = snapshot()
    if ctx.is_main:  # only rank 0 validates and averages, so only its state is the whole run's
        checkpointer.save(stored(final))
        if bundle_to is not None and iteration >= config.iterations:
            bundle(final, bundle_to)
    return final
