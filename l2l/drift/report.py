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
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch

from l2l.drift import AGES_S
from l2l.eprop.checkpoint import BUNDLED
from l2l.eprop.report import STUDY
from l2l.maml.evaluate import bundled_checkpoint, evaluate_checkpoint
from l2l.reporting import quoted_benchmark
from nmhw.io import atomic_write_bytes
from nmhw.logs import get_logger
from nmhw.registry import BackendSpec

log = get_logger(__name__)

DEFAULT_MAML_MODELS = ("32bit-noise", "4bit-noise")


@dataclass(frozen=True)
class Ablation:
    """A run that removes one part of what holds learning up (or, with options, changes it)."""

    learner: str  # "maml" (on the first MAML model) or "eprop"; "" for no ablation
    label: str
    options: dict[str, Any] = field(default_factory=dict)  # for the evaluation function
    backend_options: dict[str, Any] = field(default_factory=dict)  # pcm's: run on pcm only
    ages: tuple[str, ...] = ()
    corrections: tuple[bool, ...] = (True, False)


THREE_AGES = ("0", "1 day", "1 year")
ALIKE = {"nu_state_x": 0.5, "nu_spread_scale": 0.0}
"""pcm options under which every device drifts with one exponent (that of G = g_max/2)."""
ABLATIONS: dict[str, Ablation] = {
    "none": Ablation("", ""),
    "frozen": Ablation("maml", "batch norm frozen", {"batch_norm": "frozen"}, ages=THREE_AGES),
    "aged-head": Ablation("maml", "head as old as the body", {"head": "aged"}, ages=THREE_AGES),
    "maml-alike": Ablation(
        "maml", "every device drifts alike", backend_options=ALIKE, ages=("1 year",)
    ),
    "long-calibration": Ablation(
        "maml",
        "correction fitted on 4096 vectors (16×)",
        backend_options={"calibration_vectors": 4096},
        ages=("1 year",),
        corrections=(True,),
    ),
    "software-first-run": Ablation(
        "eprop", "first run in software", {"first_run": "software"}, ages=THREE_AGES
    ),
    "eprop-alike": Ablation(
        "eprop", "every device drifts alike", backend_options=ALIKE, ages=("1 day", "1 year")
    ),
}
"""The ablations by name (``none``: the protocol as it is)."""
FIGURE = "drift_learning_vs_age.png"


@dataclass(frozen=True)
class Run:
    """One evaluation: which learner, how old the chip, corrected or not, which ablation."""

    learner: str  # "maml" or "eprop"
    checkpoint: Path
    age: str  # a label of AGES_S
    corrected: bool
    ablation: str = "none"  # a key of ABLATIONS

    def key(self, digest: str, count: int, seed: int, backend: str) -> str:
        return "|".join(
            map(
                str,
                (
                    self.learner,
                    digest,
                    self.age,
                    self.corrected,
                    self.ablation,
                    count,
                    seed,
                    backend,
                ),
            )
        )


def _shown(path: Path) -> Path:
    """``path`` relative to the working directory where it lies below it (as the page shows it)."""
    try:
        return path.resolve().relative_to(Path.cwd())
    except ValueError:
        return path


def _sha256(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def _runs(maml: list[Path], eprop: Path, ages: list[str], backend: str) -> list[Run]:
    """Every age corrected and not (age 0 once: nothing has drifted, nothing is corrected)."""

    def over_ages(learner: str, path: Path, chosen, ablation: str = "none") -> list[Run]:
        corrections = ABLATIONS[ablation].corrections
        return [
            Run(learner, path, age, corrected, ablation)
            for age in ages
            if age in chosen
            for corrected in ((False,) if AGES_S[age] == 0 else corrections)
        ]

    runs = [r for path in maml for r in over_ages("maml", path, ages)]
    runs += over_ages("eprop", eprop, ages)
    for name, ablation in ABLATIONS.items():
        if ablation.learner and (backend == "pcm" or not ablation.backend_options):
            path = maml[0] if ablation.learner == "maml" else eprop
            runs += over_ages(ablation.learner, path, ablation.ages, name)
    return runs


def _evaluate(
    run: Run,
    *,
    tasks: int,
    trajectories: int,
    maml_seed: int,
    eprop_seed: int,
    backend: str,
    data_dir: str | os.PathLike[str] | None,
) -> dict[str, Any]:
    name, options = BackendSpec.parse(backend)
    ablation = ABLATIONS[run.ablation]
    options = {**options, **ablation.backend_options}
    age = {"drift_s": AGES_S[run.age], "drift_correct": run.corrected, **ablation.options}
    if run.learner == "maml":
        result = evaluate_checkpoint(
            run.checkpoint,
            backend=name,
            tasks=tasks,
            seed=maml_seed,
            backend_config=options,
            data_dir=data_dir,
            **age,
        )
        return {**result.public(), "checkpoint": str(_shown(run.checkpoint))}  # no machine's paths
    from l2l.eprop.evaluate import evaluate

    summary = evaluate(
        backend,
        checkpoint=run.checkpoint,
        trajectories=trajectories,
        seed=eprop_seed,
        backend_config=ablation.backend_options,
        **age,
    ).summary()
    summary.pop("devices_reprogrammed_per_trajectory")
    return summary


def _figure(
    rows: Callable[..., list[tuple[str, dict]]],
    ages: list[str],
    out: Path,
    maml_labels: dict[Path, str],
    eprop: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    x = list(range(len(ages)))
    first = next(iter(maml_labels))

    def plot(ax, learner, path, ablation, value, color, label):
        """One series per correction; lines join only neighbouring ages (no line across an age
        that was not run)."""
        for corrected, style in ((True, "-"), (False, "--")):
            found = dict(rows(learner, path, corrected, ablation))
            if not found:
                continue
            xs, ys = [x[ages.index(a)] for a in found], [value(r) for r in found.values()]
            tag = "corrected" if corrected else "not corrected"
            marker = "o" if corrected else "s"
            ax.plot(xs, ys, marker, color=color, ms=4, label=f"{label}, {tag}")
            for i in range(len(xs) - 1):
                if xs[i + 1] == xs[i] + 1:
                    ax.plot(xs[i : i + 2], ys[i : i + 2], style, color=color)

    def accuracy(r):
        return 100 * r["accuracy"][-1]

    for k, (path, label) in enumerate(maml_labels.items()):
        plot(axes[0, 0], "maml", path, "none", accuracy, f"C{k}", label)
    axes[0, 0].set_title("MAML, 5-way 5-shot Omniglot")
    plot(axes[0, 1], "maml", first, "none", accuracy, "C0", maml_labels[first])
    for k, name in enumerate(n for n, a in ABLATIONS.items() if a.learner == "maml"):
        plot(axes[0, 1], "maml", first, name, accuracy, f"C{k + 2}", ABLATIONS[name].label)
    axes[0, 1].set_title(f"MAML, {maml_labels[first]}: what holds it up (ablations)")
    for ax in axes[0]:
        ax.set_ylabel("query accuracy after 4 updates [%]")
    study = STUDY["PCM hardware"]
    for j, joint in enumerate(("base", "shoulder")):
        plot(
            axes[1, 0], "eprop", eprop, "none", lambda r, j=j: r["rmse_velocity"][j], f"C{j}", joint
        )
        axes[1, 0].axhline(float(study[j].split(" ")[0]), color=f"C{j}", lw=0.8, alpha=0.6)
    plot(
        axes[1, 0],
        "eprop",
        eprop,
        "software-first-run",
        lambda r: r["rmse_velocity"][0],
        "C2",
        "base, " + ABLATIONS["software-first-run"].label,
    )
    axes[1, 0].set_ylabel("ω RMSE after the update [rad/s]")
    axes[1, 0].set_title("e-prop, one-shot robot arm (thin lines: study, fresh PCM)")
    plot(axes[1, 1], "eprop", eprop, "none", lambda r: r["rmse_position_cm"], "C0", "chip")
    plot(
        axes[1, 1],
        "eprop",
        eprop,
        "software-first-run",
        lambda r: r["rmse_position_cm"],
        "C2",
        ABLATIONS["software-first-run"].label,
    )
    axes[1, 1].axhline(float(study[2].split(" ")[0]), color="k", lw=0.8, alpha=0.6)
    axes[1, 1].set_ylabel("end-effector RMSE after the update [cm]")
    axes[1, 1].set_title("e-prop, end effector (thin line: study, fresh PCM)")
    for ax in axes.flat:
        ax.set_xticks(x, ages)
        ax.set_xlabel("chip age after programming")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)


def _comparisons(
    rows: Callable[..., list[tuple[str, dict]]],
    ages: list[str],
    maml: Path,
    label: str,
    eprop: Path,
) -> list[str]:
    """The ablations against the full setting at the oldest age, in numbers (no reading)."""
    oldest = ages[-1]
    if AGES_S[oldest] == 0:
        return []

    def at(learner, path, corrected, ablation, age=oldest):
        return dict(rows(learner, path, corrected, ablation)).get(age)

    def acc(r):
        return "—" if r is None else f"{100 * r['accuracy'][-1]:.1f} %"

    def rmse(r):
        if r is None:
            return "—"
        v = r["rmse_velocity"]
        return f"{v[0]:.3f} / {v[1]:.3f} rad/s, {r['rmse_position_cm']:.2f} cm"

    def table(learner, path, heading, default_title, cell):
        yield heading
        yield "|---|---|---|---|"
        for name in (n for n, a in ABLATIONS.items() if a.learner in ("", learner)):
            cells = [
                cell(at(learner, path, False, name, "0")),
                cell(at(learner, path, True, name)),
                cell(at(learner, path, False, name)),
            ]
            yield f"| {ABLATIONS[name].label or default_title} | " + " | ".join(cells) + " |"

    columns = f"| fresh chip | {oldest}, corrected | {oldest}, not corrected |"
    lines = [
        f"## The ablations at {oldest}, side by side",
        "",
        *table(
            "maml",
            maml,
            f"| {label} (MAML, after 4 updates) {columns}",
            "as deployed: per-task batch norm, head fresh when read",
            acc,
        ),
        "",
        *table(
            "eprop",
            eprop,
            f"| e-prop (base / shoulder ω RMSE, end effector) {columns}",
            "as deployed: update from the chip's first run",
            rmse,
        ),
    ]
    return [*lines, ""]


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
    benchmark: str | os.PathLike[str] | None = None,
) -> Path:
    """Run every :class:`Run` (reusing finished ones from the JSON beside ``out`` if ``reuse``),
    then write the page, its JSON and its figure; the saved output of
    ``benchmarks/bench_drift.py`` in ``benchmark`` is quoted as the speed section."""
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
    for run in _runs(maml, eprop, ages, BackendSpec.parse(backend)[0]):
        count, seed = (tasks, maml_seed) if run.learner == "maml" else (trajectories, eprop_seed)
        key = run.key(digests[run.checkpoint], count, seed, backend)
        if key not in saved:
            log.info(
                "drift_run",
                learner=run.learner,
                age=run.age,
                corrected=run.corrected,
                ablation=run.ablation,
                checkpoint=str(run.checkpoint),
            )
            saved[key] = _evaluate(
                run,
                tasks=tasks,
                trajectories=trajectories,
                maml_seed=maml_seed,
                eprop_seed=eprop_seed,
                backend=backend,
                data_dir=data_dir,
            )
            atomic_write_bytes(results_path, json.dumps({"runs": saved}, indent=1).encode())
        done[key] = saved[key]

    def rows(learner: str, path: Path, corrected: bool, ablation: str = "none"):
        """(age, result) over the ages; age 0 (never corrected) stands in both columns."""
        count, seed = (tasks, maml_seed) if learner == "maml" else (trajectories, eprop_seed)
        found = []
        for age in ages:
            c = corrected and AGES_S[age] > 0
            key = Run(learner, path, age, c, ablation).key(digests[path], count, seed, backend)
            if key in done:
                found.append((age, done[key]))
        return found

    (out.parent / "figures").mkdir(parents=True, exist_ok=True)
    labels = {p: rows("maml", p, False)[0][1]["model"] for p in maml}  # by digest, not by path
    _figure(rows, ages, out.parent / "figures" / FIGURE, labels, eprop)
    atomic_write_bytes(results_path, json.dumps({"runs": done}, indent=1).encode())
    command = (
        shlex.join(["l2l", *sys.argv[1:]])
        if Path(sys.argv[0]).name == "l2l"
        else (f"l2l drift report --tasks {tasks} --trajectories {trajectories}")
    )
    lines = [
        "# Learning on an aged chip",
        "",
        (
            f"Generated by `{command}` on {platform.node() or 'this machine'} (2-core CPU dev "
            f"machine, torch {torch.__version__} CPU, {torch.get_num_threads()} thread(s)); every "
            f"run is in `{results_path.name}`."
        ),
        "",
        (
            f"The chip (`{backend}`) is deployed and programmed, then sits for the given time "
            "(`--drift-s`, `DeployedChip.age`) and is drift-corrected (`drift_correct()`: each "
            "column's affine correction fitted on 256 random calibration MVMs) unless "
            "`--no-drift-correct`. Then each task or trajectory learns as on a fresh chip: only "
            "the cells its updates change are re-programmed, fresh, next to the aged ones (how "
            "the correction stays right for them: `docs/pcm.md`, re-programming a corrected "
            "column). Age 0 is the chip as deployed (nothing drifted, nothing corrected): it "
            "stands in both columns."
        ),
        "",
        f"![learning against chip age](figures/{FIGURE})",
        "",
        f"## MAML: query accuracy after each update, {tasks} tasks (seed {maml_seed})",
        "",
        (
            f"`l2l maml evaluate --backend pcm --tasks {tasks} --seed {maml_seed} "
            "--checkpoint CHECKPOINT --drift-s SECONDS [--no-drift-correct]`"
        ),
        "",
        (
            "| model | ablation | chip age | correction | after 0 | 1 | 2 | 3 "
            "| 4 updates (± 95 % CI) |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]

    def table(learner: str, path: Path, ablation: str, cells: Callable[[dict], str]) -> list[str]:
        out = []
        found = {c: dict(rows(learner, path, c, ablation)) for c in (True, False)}
        for age in ages:
            for corrected in (True, False):
                r = found[corrected].get(age)
                if r is not None and (AGES_S[age] > 0 or not corrected):
                    tag = "—" if AGES_S[age] == 0 else ("yes" if corrected else "no")
                    title = ABLATIONS[ablation].label or "—"
                    out.append(f"| {title} | {age} | {tag} | {cells(r)} |")
        return out

    def maml_cells(r: dict) -> str:
        steps = " | ".join(_pct(r, s) for s in range(4))
        return f"{steps} | **{_pct(r, 4)}** ± {100 * r['ci95'][4]:.1f}"

    def eprop_cells(r: dict) -> str:
        v, sd, before = (
            r["rmse_velocity"],
            r["rmse_velocity_std"],
            r["before_update"]["rmse_velocity"],
        )
        return (
            f"{v[0]:.3f} ± {sd[0]:.3f} | {v[1]:.3f} ± {sd[1]:.3f} | {r['rmse_position_cm']:.2f} "
            f"± {r['rmse_position_cm_std']:.2f} | {before[0]:.3f} / {before[1]:.3f} "
            f"| {r['devices_reprogrammed']:,.0f}"
        )

    first = next(iter(labels))
    maml_ablations = [n for n, a in ABLATIONS.items() if a.learner == "maml"]
    for path, label in labels.items():
        for name in ["none", *(maml_ablations if path == first else [])]:
            lines += [f"| {label} {row}" for row in table("maml", path, name, maml_cells)]
    b, s, cm = STUDY["PCM hardware"][:3]
    lines += [
        "",
        (
            f"Ablations (on {labels[first]} only): *batch norm frozen* normalises with "
            "statistics measured once on the fresh chip from the 100 calibration images instead "
            'of each batch\'s own (`batch_norm="frozen"`); *head as old as the body* programs the '
            "head on a core of its own that sits as long as the chip's age after every "
            'programming, drift-corrected or not like the body (`head="aged"`), instead of '
            "reading it fresh; *every device drifts alike* runs `pcm:nu_state_x=0.5,"
            "nu_spread_scale=0` (one drift exponent for all, that of G = g_max/2 without "
            "device-to-device spread: what a column's correction can undo exactly); *correction "
            "fitted on 4096 vectors* runs `pcm:calibration_vectors=4096`."
        ),
        "",
        f"## e-prop: one-shot learning of {trajectories} held-out targets (seed {eprop_seed})",
        "",
        (
            f"`l2l eprop evaluate --backend pcm --trajectories {trajectories} --seed {eprop_seed} "
            f"--checkpoint {_shown(eprop)} --drift-s SECONDS [--no-drift-correct]`"
        ),
        "",
        (
            "| ablation | chip age | correction | ω RMSE base [rad/s] | shoulder | end effector, "
            "kinematic [cm] | before the update: base / shoulder [rad/s] | devices re-programmed |"
        ),
        "|---|---|---|---|---|---|---|---|",
        *[
            row
            for name, a in ABLATIONS.items()
            if a.learner in ("", "eprop")
            for row in table("eprop", eprop, name, eprop_cells)
        ],
        f"| study, fresh PCM hardware (4 trajectories) | — | — | {b} | {s} | {cm} | — | — |",
        "",
        (
            "Mean ± std over trajectories. Ablation *first run in software*: the update is "
            "computed from the float32 trainee's first 250 ms instead of the chip's "
            '(`first_run="software"`); the second run, with the update programmed, stays on the '
            "aged chip. *Every device drifts alike*: `pcm:nu_state_x=0.5,nu_spread_scale=0`."
        ),
        "",
        *_comparisons(rows, ages, first, labels[first], eprop),
        *quoted_benchmark(
            benchmark,
            "Speed: a year-old evaluation against a fresh one",
            "Aging is a clock: each device's drift is one vectorised expression of its age, "
            "evaluated when the array is next read. As printed by `benchmarks/bench_drift.py` "
            "(its first line gives threads, tasks and repeats):",
        ),
    ]
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_bytes(out, "\n".join(lines).encode())
    return out
