"""One-shot learning of held-out targets on a backend, and what the arm makes of it (SPEC §4).

On hardware, the trainee's input and recurrent weights (5 + 250 rows × 250 columns) are deployed
on **one core** through ``nmhw.deploy``; every step's synaptic currents come from the core.
The first 250 ms run on the core (all trajectories as one batch: they share θ), the host
computes each trajectory's update from that run's spikes and ψ and the LSG's learning signals
(the LSG stays in software), re-programs only the changed cells, runs the second 250 ms on the
core, and restores θ for the next trajectory. ``backend="software"`` runs the same in float32
torch without a chip. The kinematic and the simulated physical arm then execute the commands.
"""

from __future__ import annotations

import os
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

import torch

from l2l.eprop.checkpoint import BUNDLED, networks_from, read_checkpoint
from l2l.eprop.eligibility import weight_change
from l2l.eprop.natural_eprop import apply_update, meta_loss, presynaptic, run_episode
from l2l.eprop.networks import LearningSignalGenerator, Trainee
from l2l.eprop.recurrent import simulate
from l2l.eprop.task import TaskBatch, TaskConfig, clock, sample_tasks
from l2l.robot import ARMS_BY_NAME, Robot, make_robot
from nmhw.deploy import AgeReport
from nmhw.logs import get_logger
from nmhw.registry import BackendSpec

log = get_logger(__name__)
SOFTWARE = "software"
LAYER = "synapses"
FIRST_RUNS = ("chip", "software")
"""Where the run the update is computed from takes place (``evaluate``'s ``first_run``)."""
GATE_TRAJECTORIES = 256
"""Held-out targets (seed 1234) on which a run's best weights must beat the bundle to replace
it: on 16 the standard error of a mean is as large as the differences between candidates."""


@dataclass
class EvaluationResult:
    """Per-trajectory errors, plus the traces the report plots."""

    backend: str
    tasks: TaskBatch
    omega_before: torch.Tensor  # (N, T, 2)
    omega_after: torch.Tensor  # (N, T, 2)
    paths_m: dict[str, torch.Tensor]  # arm -> (N, T, 3) after the update
    paths_before_m: dict[str, torch.Tensor]
    devices_reprogrammed: torch.Tensor  # (N,)
    weights_before: torch.Tensor  # (5 + n, n) of trajectory 0 as the core holds them
    weights_after: torch.Tensor
    encoding: str = "onehot"
    extra: dict[str, Any] = field(default_factory=dict)

    @staticmethod
    def _rmse_velocity(omega: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ((omega - target) ** 2).mean(1).sqrt()  # (N, 2)

    @staticmethod
    def _rmse_cm(path: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
        return ((path - target) ** 2).sum(-1).mean(-1).sqrt() * 100  # (N,)

    def rmse_velocity(self, before: bool = False) -> torch.Tensor:
        return self._rmse_velocity(
            self.omega_before if before else self.omega_after, self.tasks.omega
        )

    def omega_rms(self, before: bool = False) -> torch.Tensor:
        """Per-trajectory RMS of the commanded velocities (N, 2): how much the arm is told to
        move."""
        return ((self.omega_before if before else self.omega_after) ** 2).mean(1).sqrt()

    def target_omega_rms(self) -> torch.Tensor:
        return (self.tasks.omega**2).mean(1).sqrt()

    def rmse_position_cm(self, arm: str = "kinematic", before: bool = False) -> torch.Tensor:
        paths = self.paths_before_m if before else self.paths_m
        return self._rmse_cm(paths[arm], self.tasks.position_m)

    def summary(self) -> dict[str, Any]:
        def ms(t: torch.Tensor) -> dict[str, Any]:
            return {"mean": t.mean(0).tolist(), "std": t.std(0, unbiased=len(t) > 1).tolist()}

        vel, vel0 = self.rmse_velocity(), self.rmse_velocity(before=True)
        first = next(iter(self.paths_m))
        pos = {arm: self.rmse_position_cm(arm) for arm in self.paths_m}
        pos0 = {arm: self.rmse_position_cm(arm, before=True) for arm in self.paths_m}
        return {
            "backend": self.backend,
            "trajectories": len(self.tasks),
            "encoding": self.encoding,
            "rmse_velocity": vel.mean(0).tolist(),
            "rmse_velocity_std": vel.std(0, unbiased=len(vel) > 1).tolist(),
            "rmse_position_cm": float(pos[first].mean()),
            "rmse_position_cm_std": float(pos[first].std(unbiased=len(vel) > 1)),
            "rmse_position_cm_by_arm": {arm: ms(v) for arm, v in pos.items()},
            "before_update": {
                "rmse_velocity": vel0.mean(0).tolist(),
                "omega_rms": self.omega_rms(before=True).mean(0).tolist(),
                "rmse_position_cm_by_arm": {arm: ms(v) for arm, v in pos0.items()},
            },
            "target_omega_rms": self.target_omega_rms().mean(0).tolist(),
            "devices_reprogrammed": float(self.devices_reprogrammed.float().mean()),
            "devices_reprogrammed_per_trajectory": self.devices_reprogrammed.tolist(),
            **self.extra,
        }


def _hardware_episode(
    trainee: Trainee,
    learning_signal: torch.Tensor,
    backend: str,
    seed: int,
    backend_config: dict[str, Any] | None,
    drift_s: float,
    drift_correct: bool,
    first_run: str,
):
    from nmhw.deploy import deploy  # the deployment API is the only way to the cores

    n_traj, steps = learning_signal.shape[:2]
    group = trainee.group
    x = clock(steps)
    theta = trainee.theta().detach()
    u_range = torch.ones(1, theta.shape[0])  # u_t = [clock, spikes] lies in [0, 1]
    # That one vector is the inputs' range, not data to measure output gains on: those keep the
    # backend's own ranges.
    chip = deploy(
        trainee,
        backend=backend,
        cores=1,
        seed=seed,
        calibration=u_range,
        calibrate_outputs=False,
        backend_config=backend_config or {},
    )
    layer = getattr(chip.model, LAYER)

    def run(batch: int, synapses=layer):
        return simulate(
            group,
            [x[t].expand(batch, -1) for t in range(steps)],
            lambda d, z: synapses(torch.cat([d, z], -1)),
        )

    try:
        age = chip.age(drift_s, correct=drift_correct)
        first = run(n_traj) if first_run == "chip" else run(n_traj, lambda u: u @ theta)
        delta = weight_change(presynaptic(x, first.z), first.psi, learning_signal, group.alpha)
        theta1 = apply_update(theta, delta)
        weights_before = chip.read_weights(LAYER).T.clone()
        z2, devices = [], []
        for i in range(n_traj):
            report = chip.program_weights(LAYER, theta1[i].T)
            devices.append(int(report.devices_programmed))
            if i == 0:
                weights_after = chip.read_weights(LAYER).T.clone()
            z2.append(run(1).z)
            chip.program_weights(LAYER, theta.T)  # restore θ for the next trajectory
        computes_on = chip.cores[0].describe().backend  # a remote core names the hosted backend
        log.info("hardware_episode", backend=backend, trajectories=n_traj, stats=chip.stats())
    finally:
        chip.close()
    return (
        first.z,
        torch.cat(z2),
        torch.tensor(devices),
        weights_before,
        weights_after,
        age,
        computes_on,
    )


def evaluate(
    backend: str = SOFTWARE,
    *,
    checkpoint: str | os.PathLike[str] | None = None,
    trajectories: int = 16,
    seed: int = 1234,
    device: str = "cpu",
    backend_config: dict[str, Any] | None = None,
    arms: Mapping[str, Robot] | None = None,
    drift_s: float = 0.0,
    drift_correct: bool = True,
    first_run: str = "chip",
) -> EvaluationResult:
    """One-shot learning of ``trajectories`` held-out targets (drawn with ``seed``) on ``backend``
    (a backend name or spec such as ``"pcm:preset=pcmlike"``; ``backend_config`` adds options).

    ``arms`` execute the commands (default: the kinematic and the simulated physical arm; pass
    a real arm's :class:`~l2l.robot.Robot` driver to move it). The summary's headline
    ``rmse_position_cm`` is the first arm's.

    On hardware the deployed chip first sits ``drift_s`` seconds and is drift-corrected unless
    ``drift_correct`` is False (``DeployedChip.age``); software does not age. ``first_run=
    "software"`` is an ablation: the update is computed from the float32 trainee's first run
    instead of the chip's (the second run stays on the chip)."""
    if first_run not in FIRST_RUNS:
        raise ValueError(f"first_run must be one of {FIRST_RUNS}, got {first_run!r}")
    if trajectories < 1:
        raise ValueError(f"trajectories must be at least 1, got {trajectories}")
    state = read_checkpoint(checkpoint or BUNDLED)
    task_config = TaskConfig(**state["config"]["task"])
    trainee, lsg = networks_from(state)
    tasks = sample_tasks(trajectories, torch.Generator().manual_seed(seed), task_config)
    extra: dict[str, Any] = {"label": backend}
    with torch.no_grad():
        if backend == SOFTWARE:
            dev = torch.device(device)
            ep = run_episode(trainee.to(dev), lsg.to(dev), tasks.to(dev))
            z1, z2 = ep.first.z.cpu(), ep.second.z.cpu()
            trainee.cpu()
            devices = torch.zeros(trajectories, dtype=torch.long)
            w0, w1 = ep.theta.cpu(), ep.theta_updated[0].cpu()
            age = AgeReport(
                drift_s=drift_s, drift_corrected=False, chip_time_s=drift_s, backend_drifts=False
            )
        else:
            name, options = BackendSpec.parse(backend)
            learning_signal, _ = lsg(tasks.lsg_input)
            config = {**options, **(backend_config or {})}
            z1, z2, devices, w0, w1, age, computes_on = _hardware_episode(
                trainee,
                learning_signal,
                name,
                seed,
                config,
                drift_s,
                drift_correct,
                first_run,
            )
            extra = {
                "computes_on": computes_on,
                "label": BackendSpec(name, config).label(computes_on),
            }
        omega_before, omega_after = trainee.velocities(z1), trainee.velocities(z2)
    arms = dict(arms) if arms else {name: make_robot(name) for name in ARMS_BY_NAME}
    return EvaluationResult(
        backend=backend,
        tasks=tasks,
        omega_before=omega_before,
        omega_after=omega_after,
        paths_m={n: a.execute(omega_after).end_effector_m for n, a in arms.items()},
        paths_before_m={n: a.execute(omega_before).end_effector_m for n, a in arms.items()},
        devices_reprogrammed=devices,
        weights_before=w0,
        weights_after=w1,
        encoding=task_config.encoding,
        extra={
            "checkpoint_iterations": int(state["iteration"]),
            "seed": seed,
            "age": age.model_dump(),
            **({"first_run": first_run} if first_run != "chip" else {}),
            **extra,
        },
    )


def validation_scores(
    trainee: Trainee, lsg: LearningSignalGenerator, tasks: TaskBatch, *, clamp_angles: bool
) -> dict[str, float]:
    """What meta-training monitors: one-shot learning of ``tasks`` in software by the networks as
    they are — the meta-loss (``clamp_angles`` as in training), and the mean over trajectories of
    each joint's ω RMSE and of the kinematic arm's end-effector RMSE, as :func:`evaluate`
    reports them."""
    with torch.no_grad():
        episode = run_episode(trainee, lsg, tasks)
        loss, _ = meta_loss(episode, tasks, clamp_angles=clamp_angles)
    omega = episode.omega.cpu()
    velocity = EvaluationResult._rmse_velocity(omega, tasks.omega.cpu()).mean(0)
    path = make_robot("kinematic").execute(omega).end_effector_m
    return {
        "loss": float(loss),
        "rmse_base": float(velocity[0]),
        "rmse_shoulder": float(velocity[1]),
        "rmse_cm": float(EvaluationResult._rmse_cm(path, tasks.position_m.cpu()).mean()),
    }


def format_result(result: EvaluationResult) -> str:
    """A short human-readable table of one evaluation."""
    s = result.summary()
    lines = [
        (
            f"backend {s['backend']}: {s['trajectories']} held-out trajectories "
            f"(checkpoint at {s['checkpoint_iterations']} iterations, "
            f"{s['encoding']} position code)"
        )
    ]
    for label, vel, pos in (
        (
            "before update",
            s["before_update"]["rmse_velocity"],
            s["before_update"]["rmse_position_cm_by_arm"],
        ),
        ("after update ", s["rmse_velocity"], s["rmse_position_cm_by_arm"]),
    ):
        arms = ", ".join(f"{a} {v['mean']:.2f} ± {v['std']:.2f} cm" for a, v in pos.items())
        lines.append(
            f"  {label}: ω RMSE base {vel[0]:.4f}, shoulder {vel[1]:.4f} rad/s; end effector {arms}"
        )
    sd = s["rmse_velocity_std"]
    lines.append(f"  ω RMSE std over trajectories: {sd[0]:.4f} / {sd[1]:.4f} rad/s")
    moved, target = s["before_update"]["omega_rms"], s["target_omega_rms"]
    lines.append(
        f"  commanded ω RMS before the update: {moved[0]:.3f} / {moved[1]:.3f} rad/s "
        f"(targets {target[0]:.3f} / {target[1]:.3f})"
    )
    lines.append(f"  devices re-programmed per update: {s['devices_reprogrammed']:.0f}")
    lines.append(f"  chip: {AgeReport(**s['age']).describe()}")
    return "\n".join(lines)
