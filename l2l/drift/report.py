"""``l2l drift report``: few-shot (MAML) and one-shot (e-prop) learning on a chip aged 0 s to a
year, with and without the drift correction, and the runs that remove what holds it up.

Every number in the page comes from :func:`l2l.maml.evaluate.evaluate_checkpoint` and
:func:`l2l.eprop.evaluate.evaluate` with ``drift_s`` (:mod:`l2l.drift.runs`); each run is kept in
a JSON file beside the page as it finishes, so an interrupted report resumes (``--reuse``) where
it stopped. A run is known by its settings and the checkpoint's SHA-256, so a replaced checkpoint
is run again.
"""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any

import torch

from l2l.drift import AGES_S
from l2l.drift.figure import FIGURE, draw_figure
from l2l.drift.runs import ABLATIONS, Results, checkpoint_digest, plan, run_missing, shown
from l2l.eprop.checkpoint import BUNDLED
from l2l.eprop.tables import study_cells
from l2l.maml.evaluate import bundled_checkpoint
from l2l.reporting import quoted_benchmark, saved_numbers
from nmhw.errors import StateError
from nmhw.io import atomic_write_bytes
from nmhw.registry import BackendSpec

DEFAULT_MAML_MODELS = ("32bit-noise", "4bit-noise")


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


def _maml_cells(r: dict[str, Any]) -> str:
    steps = " | ".join(_pct(r, s) for s in range(4))
    return f"{steps} | **{_pct(r, 4)}** ± {100 * r['ci95'][4]:.1f}"


def _eprop_cells(r: dict[str, Any]) -> str:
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


def _table(
    results: Results,
    learner: str,
    path: Path,
    ablation: str,
    cells: Callable[[dict[str, Any]], str],
) -> Iterator[str]:
    """One learner's rows of one ablation: each age corrected and not (age 0 once), without the
    model column."""
    found = {c: dict(results.rows(learner, path, c, ablation)) for c in (True, False)}
    for age in results.ages:
        for corrected in (True, False):
            r = found[corrected].get(age)
            if r is not None and (AGES_S[age] > 0 or not corrected):
                tag = "—" if AGES_S[age] == 0 else ("yes" if corrected else "no")
                title = ABLATIONS[ablation].label or "—"
                yield f"| {title} | {age} | {tag} | {cells(r)} |"


def _maml_section(results: Results, labels: dict[Path, str]) -> list[str]:
    """Every MAML model over the ages, and the first one's ablations."""
    first = next(iter(labels))
    maml_ablations = [n for n, a in ABLATIONS.items() if a.learner == "maml"]
    lines = [
        f"## MAML: query accuracy after each update, {results.tasks} tasks "
        f"(seed {results.maml_seed})",
        "",
        (
            f"`l2l maml evaluate --backend pcm --tasks {results.tasks} --seed {results.maml_seed} "
            "--checkpoint CHECKPOINT --drift-s SECONDS [--no-drift-correct]`"
        ),
        "",
        (
            "| model | ablation | chip age | correction | after 0 | 1 | 2 | 3 "
            "| 4 updates (± 95 % CI) |"
        ),
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for path, label in labels.items():
        for name in ["none", *(maml_ablations if path == first else [])]:
            lines += [
                f"| {label} {row}" for row in _table(results, "maml", path, name, _maml_cells)
            ]
    return [
        *lines,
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
    ]


def _eprop_section(results: Results, eprop: Path) -> list[str]:
    """e-prop over the ages, its ablations, and the study's fresh hardware."""
    b, s, cm, _ = study_cells("PCM hardware")
    trajectories, seed = results.trajectories, results.eprop_seed
    return [
        f"## e-prop: one-shot learning of {trajectories} held-out targets (seed {seed})",
        "",
        (
            f"`l2l eprop evaluate --backend pcm --trajectories {trajectories} --seed {seed} "
            f"--checkpoint {shown(eprop)} --drift-s SECONDS [--no-drift-correct]`"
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
            for row in _table(results, "eprop", eprop, name, _eprop_cells)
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
    ]


def _command(tasks: int, trajectories: int) -> str:
    """The report's command line as run (its essentials when called from Python)."""
    if Path(sys.argv[0]).name == "l2l":
        return shlex.join(["l2l", *sys.argv[1:]])
    return f"l2l drift report --tasks {tasks} --trajectories {trajectories}"


def _introduction(results: Results, json_name: str) -> list[str]:
    return [
        "# Learning on an aged chip",
        "",
        (
            f"Generated by `{_command(results.tasks, results.trajectories)}` on "
            f"{platform.node() or 'this machine'} (2-core CPU dev machine, torch "
            f"{torch.__version__} CPU, {torch.get_num_threads()} thread(s)); every run is in "
            f"`{json_name}`."
        ),
        "",
        (
            f"The chip (`{results.backend}`) is deployed and programmed, then sits for the given "
            "time (`--drift-s`, `DeployedChip.age`) and is drift-corrected (`drift_correct()`: "
            "each column's affine correction fitted on 256 random calibration MVMs) unless "
            "`--no-drift-correct`. Then each task or trajectory learns as on a fresh chip: only "
            "the cells its updates change are re-programmed, fresh, next to the aged ones (how "
            "the correction stays right for them: `docs/pcm.md`, re-programming a corrected "
            "column). Age 0 is the chip as deployed (nothing drifted, nothing corrected): it "
            "stands in both columns."
        ),
        "",
        f"![learning against chip age](figures/{FIGURE})",
        "",
    ]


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
    """Run every :class:`~l2l.drift.runs.Run` (reusing finished ones from the JSON beside
    ``out`` if ``reuse``), then write the page, its JSON and its figure; the saved output of
    ``benchmarks/bench_drift.py`` in ``benchmark`` is quoted as the speed section."""
    out = Path(out)
    results_path = out.with_suffix(".json")
    ages = ages or list(AGES_S)
    unknown = [a for a in ages if a not in AGES_S]
    if unknown:
        raise ValueError(f"unknown ages {unknown}; choose from {', '.join(AGES_S)}")
    maml = [Path(p) for p in (maml_checkpoints or map(bundled_checkpoint, DEFAULT_MAML_MODELS))]
    eprop = Path(eprop_checkpoint or BUNDLED)
    digests = {p: checkpoint_digest(p) for p in [*maml, eprop]}
    saved = (
        saved_numbers(results_path, dict, "delete it or drop --reuse").get("runs", {})
        if reuse and results_path.is_file()
        else {}
    )
    if not all(isinstance(r, dict) for r in saved.values()):
        raise StateError(
            f"{results_path}: its runs are not the saved runs; delete it or drop --reuse"
        )
    results = Results(ages, backend, tasks, trajectories, maml_seed, eprop_seed, digests)
    runs = plan(maml, eprop, ages, BackendSpec.parse(backend)[0])
    run_missing(runs, results, saved, results_path, data_dir)

    (out.parent / "figures").mkdir(parents=True, exist_ok=True)
    labels = {p: results.rows("maml", p, False)[0][1]["model"] for p in maml}  # by digest
    draw_figure(results.rows, ages, out.parent / "figures" / FIGURE, labels, eprop)
    atomic_write_bytes(results_path, json.dumps({"runs": results.done}, indent=1).encode())
    first = next(iter(labels))
    lines = [
        *_introduction(results, results_path.name),
        *_maml_section(results, labels),
        *_eprop_section(results, eprop),
        *_comparisons(results.rows, ages, first, labels[first], eprop),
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
