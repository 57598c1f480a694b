"""``l2l drift report``: few-shot (MAML) and one-shot (e-prop) learning on a chip aged 0 s to a
year, with and without the drift correction, and the runs that remove what holds it up.

Every number in the page comes from :func:`l2l.maml.evaluate.evaluate_checkpoint` and
:func:`l2l.eprop.evaluate.evaluate` with ``drift_s``; each run is kept in a JSON file beside the
page as it finishes, so an interrupted report resumes (``--reuse``) where it stopped. A run is
known by its settings and the checkpoint's SHA-256, so a replaced checkpoint is run again.
"""

from __future__ import annotations

import hashlib
import json
import os
import platform
import shlex
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import torch

from l2l.drift import AGES_S
from l2l.eprop.checkpoint import BUNDLED
from l2l.eprop.report import STUDY
from l2l.maml.evaluate import bundled_checkpoint, evaluate_checkpoint
from nmhw.io import atomic_write_bytes
from nmhw.logs import get_logger

log = get_logger(__name__)

DEFAULT_MAML_MODELS = ("32bit-noise", "4bit-noise")
ABLATION_AGES = ("0", "1 day", "1 year")
"""Ages of the frozen-batch-norm ablation (on the first MAML model)."""
FIGURE = "drift_learning_vs_age.png"


@dataclass(frozen=True)
class Run:
    """One evaluation: which learner, how old the chip, corrected or not, which ablation."""

    learner: str  # "maml" or "eprop"
    checkpoint: Path
    age: str  # a label of AGES_S
    corrected: bool
    batch_norm: str = "task"

    def key(self, digest: str, count: int, seed: int, backend: str) -> str:
        return "|".join(map(str, (self.learner, digest, self.age, self.corrected, self.batch_norm,
                                  count, seed, backend)))


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _runs(maml: list[Path], eprop: Path, ages: list[str]) -> list[Run]:
    """Every age corrected and not (age 0 once: nothing has drifted, nothing is corrected)."""
    def over_ages(learner: str, path: Path, chosen: list[str], batch_norm: str = "task") -> list[Run]:
        return [Run(learner, path, age, corrected, batch_norm) for age in chosen
                for corrected in ((False,) if AGES_S[age] == 0 else (True, False))]

    runs = [r for path in maml for r in over_ages("maml", path, ages)]
    runs += over_ages("maml", maml[0], [a for a in ABLATION_AGES if a in ages], "frozen")
    return runs + over_ages("eprop", eprop, ages)


def _evaluate(run: Run, *, tasks: int, trajectories: int, maml_seed: int, eprop_seed: int,
              backend: str, data_dir: str | os.PathLike[str] | None) -> dict[str, Any]:
    from nmhw.cli.options import backend_spec

    name, options = backend_spec(backend)
    age = {"drift_s": AGES_S[run.age], "drift_correct": run.corrected}
    if run.learner == "maml":
        result = evaluate_checkpoint(run.checkpoint, backend=name, tasks=tasks, seed=maml_seed,
                                     backend_config=options, data_dir=data_dir,
                                     batch_norm=run.batch_norm, **age)
        return result.public()
    from l2l.eprop.evaluate import evaluate

    summary = evaluate(backend, checkpoint=run.checkpoint, trajectories=trajectories,
                       seed=eprop_seed, **age).summary()
    summary.pop("devices_reprogrammed_per_trajectory")
    return summary


def _figure(rows: Callable[..., list[tuple[str, dict]]], ages: list[str], out: Path,
            maml_labels: dict[Path, str], eprop: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(15, 4.2))
    x = range(len(ages))

    def series(learner, path, corrected, batch_norm, value):
        found = dict(rows(learner, path, corrected, batch_norm))
        return [value(found[a]) if a in found else float("nan") for a in ages]

    for k, (path, label) in enumerate(maml_labels.items()):
        for corrected, style in ((True, "-o"), (False, "--s")):
            y = series("maml", path, corrected, "task", lambda r: 100 * r["accuracy"][-1])
            axes[0].plot(x, y, style, color=f"C{k}",
                         label=f"{label}, {'corrected' if corrected else 'not corrected'}")
    first = next(iter(maml_labels))
    for corrected, style in ((True, ":^"), (False, ":v")):
        y = series("maml", first, corrected, "frozen", lambda r: 100 * r["accuracy"][-1])
        axes[0].plot(x, y, style, color="C3", label=f"{maml_labels[first]}, batch norm frozen, "
                     f"{'corrected' if corrected else 'not corrected'}")
    axes[0].set_ylabel("query accuracy after 4 updates [%]")
    axes[0].set_title("MAML, 5-way 5-shot Omniglot")
    study_velocity = [float(v.split(" ")[0]) for v in STUDY["PCM hardware"][:2]]
    study_cm = float(STUDY["PCM hardware"][2].split(" ")[0])
    for corrected, style in ((True, "-o"), (False, "--s")):
        tag = "corrected" if corrected else "not corrected"
        for j, joint in enumerate(("base", "shoulder")):
            y = series("eprop", eprop, corrected, "task", lambda r, j=j: r["rmse_velocity"][j])
            axes[1].plot(x, y, style, color=f"C{j}", label=f"{joint}, {tag}")
        y = series("eprop", eprop, corrected, "task", lambda r: r["rmse_position_cm"])
        axes[2].plot(x, y, style, color="C0", label=f"kinematic arm, {tag}")
    for j, v in enumerate(study_velocity):
        axes[1].axhline(v, color=f"C{j}", lw=0.8, alpha=0.6)
    axes[1].text(0, study_velocity[0], " study, fresh PCM", va="bottom", fontsize=8)
    axes[2].axhline(study_cm, color="k", lw=0.8, alpha=0.6)
    axes[2].text(0, study_cm, " study, fresh PCM", va="bottom", fontsize=8)
    axes[1].set_ylabel("ω RMSE after the update [rad/s]")
    axes[1].set_title("e-prop, one-shot robot arm")
    axes[2].set_ylabel("end-effector RMSE after the update [cm]")
    axes[2].set_title("e-prop, end effector")
    for ax in axes:
        ax.set_xticks(list(x), ages)
        ax.set_xlabel("chip age after programming")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _pct(r: dict[str, Any], step: int) -> str:
    return f"{100 * r['accuracy'][step]:.1f}"


def write_report(
    out: str | os.PathLike[str] = "docs/results-drift.md",
    *,
    maml_checkpoints: list[Path] | None = None,
    eprop_checkpoint: str | os.PathLike[str] | None = None,
    backend: str = "pcm",
    ages: list[str] | None = None,
    tasks: int = 100,
    trajectories: int = 32,
    maml_seed: int = 0,
    eprop_seed: int = 7,
    data_dir: str | os.PathLike[str] | None = None,
    reuse: bool = False,
) -> Path:
    """Run every :class:`Run` (reusing finished ones from the JSON beside ``out`` if ``reuse``),
    then write the page, its JSON and its figure."""
    out = Path(out)
    results_path = out.with_suffix(".json")
    ages = ages or list(AGES_S)
    unknown = [a for a in ages if a not in AGES_S]
    if unknown:
        raise ValueError(f"unknown ages {unknown}; choose from {', '.join(AGES_S)}")
    maml = [Path(p) for p in (maml_checkpoints or map(bundled_checkpoint, DEFAULT_MAML_MODELS))]
    eprop = Path(eprop_checkpoint or BUNDLED)
    digests = {p: _sha256(p) for p in [*maml, eprop]}
    saved = json.loads(results_path.read_text())["runs"] if reuse and results_path.is_file() else {}
    done: dict[str, dict[str, Any]] = {}
    for run in _runs(maml, eprop, ages):
        count, seed = (tasks, maml_seed) if run.learner == "maml" else (trajectories, eprop_seed)
        key = run.key(digests[run.checkpoint], count, seed, backend)
        if key not in saved:
            log.info("drift_run", learner=run.learner, age=run.age, corrected=run.corrected,
                     batch_norm=run.batch_norm, checkpoint=str(run.checkpoint))
            saved[key] = _evaluate(run, tasks=tasks, trajectories=trajectories, maml_seed=maml_seed,
                                   eprop_seed=eprop_seed, backend=backend, data_dir=data_dir)
            atomic_write_bytes(results_path, json.dumps({"runs": saved}, indent=1).encode())
        done[key] = saved[key]

    def rows(learner: str, path: Path, corrected: bool, batch_norm: str = "task"):
        """(age, result) over the ages; age 0 (never corrected) stands in both columns."""
        count, seed = (tasks, maml_seed) if learner == "maml" else (trajectories, eprop_seed)
        found = []
        for age in ages:
            c = corrected and AGES_S[age] > 0
            key = Run(learner, path, age, c, batch_norm).key(digests[path], count, seed, backend)
            if key in done:
                found.append((age, done[key]))
        return found

    (out.parent / "figures").mkdir(parents=True, exist_ok=True)
    labels = {p: next(r["model"] for r in done.values() if r.get("checkpoint") == str(p)) for p in maml}
    _figure(rows, ages, out.parent / "figures" / FIGURE, labels, eprop)
    atomic_write_bytes(results_path, json.dumps({"runs": done}, indent=1).encode())
    command = shlex.join(["l2l", *sys.argv[1:]]) if Path(sys.argv[0]).name == "l2l" else (
        f"l2l drift report --tasks {tasks} --trajectories {trajectories}")
    lines = [
        "# Learning on an aged chip",
        "",
        (f"Generated by `{command}` on {platform.node() or 'this machine'} (2-core CPU dev machine, "
         f"torch {torch.__version__} CPU, {torch.get_num_threads()} thread(s)); every run is in "
         f"`{results_path.name}`."),
        "",
        (f"The chip (`{backend}`) is deployed and programmed, then sits for the given time "
         "(`--drift-s`, `DeployedChip.age`) and is drift-corrected (`drift_correct()`: each column's "
         "affine correction fitted on 256 random calibration MVMs) unless `--no-drift-correct`. "
         "Then each task or trajectory learns as on a fresh chip: only the cells its updates change "
         "are re-programmed, fresh, next to the aged ones, and programming re-fits the correction "
         "of the columns it wrote. Age 0 is the chip as deployed (nothing drifted, nothing "
         "corrected): it stands in both columns."),
        "",
        f"![learning against chip age](figures/{FIGURE})",
        "",
        f"## MAML: query accuracy after each update, {tasks} tasks (seed {maml_seed})",
        "",
        "`l2l maml evaluate --backend pcm --tasks N --seed S --drift-s SECONDS [--no-drift-correct]`",
        "",
        "| model | chip age | correction | batch norm | after 0 | 1 | 2 | 3 | 4 updates (± 95 % CI) |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for path, label in labels.items():
        for bn in ("task", "frozen"):
            for age_row in zip(rows("maml", path, True, bn), rows("maml", path, False, bn)):
                for corrected, (age, r) in zip((True, False), age_row):
                    if AGES_S[age] == 0 and not corrected:
                        continue
                    tag = "—" if AGES_S[age] == 0 else ("yes" if corrected else "no")
                    steps = " | ".join(_pct(r, s) for s in range(4))
                    lines.append(f"| {label} | {age} | {tag} | {'per task' if bn == 'task' else 'frozen'} "
                                 f"| {steps} | **{_pct(r, 4)}** ± {100 * r['ci95'][4]:.1f} |")
    b, s, cm = STUDY["PCM hardware"][:3]
    lines += [
        "",
        ("Batch norm \"frozen\" (ablation, first model only): statistics measured once on the fresh "
         "chip from the 100 calibration images, instead of each batch's own."),
        "",
        f"## e-prop: one-shot learning of {trajectories} held-out targets (seed {eprop_seed})",
        "",
        f"`l2l eprop evaluate --backend pcm --trajectories {trajectories} --seed {eprop_seed} "
        f"--checkpoint {eprop} --drift-s SECONDS [--no-drift-correct]`",
        "",
        ("| chip age | correction | ω RMSE base [rad/s] | shoulder | end effector, kinematic [cm] "
         "| before the update: base / shoulder [rad/s] | devices re-programmed |"),
        "|---|---|---|---|---|---|---|",
    ]
    for age_row in zip(rows("eprop", eprop, True), rows("eprop", eprop, False)):
        for corrected, (age, r) in zip((True, False), age_row):
            if AGES_S[age] == 0 and not corrected:
                continue
            tag = "—" if AGES_S[age] == 0 else ("yes" if corrected else "no")
            v, sd, before = r["rmse_velocity"], r["rmse_velocity_std"], r["before_update"]["rmse_velocity"]
            lines.append(f"| {age} | {tag} | {v[0]:.3f} ± {sd[0]:.3f} | {v[1]:.3f} ± {sd[1]:.3f} "
                         f"| {r['rmse_position_cm']:.2f} ± {r['rmse_position_cm_std']:.2f} "
                         f"| {before[0]:.3f} / {before[1]:.3f} | {r['devices_reprogrammed']:,.0f} |")
    lines += [
        f"| study, fresh PCM hardware (4 trajectories) | — | {b} | {s} | {cm} | — | — |",
        "",
        "Mean ± std over trajectories.",
        "",
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, "\n".join(lines).encode())
    return out
