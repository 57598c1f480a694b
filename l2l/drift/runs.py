"""The runs of ``l2l drift report``: which evaluations (every age, corrected and not, and the
ablations that remove what holds learning up), how each one runs, and the finished ones, kept in
a JSON file as each finishes so that an interrupted report resumes where it stopped.
"""

from __future__ import annotations

import hashlib
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from l2l.drift import AGES_S
from l2l.maml.evaluate import evaluate_checkpoint
from nmhw.errors import StateError
from nmhw.io import atomic_write_bytes
from nmhw.logs import get_logger

log = get_logger(__name__)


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


def shown(path: Path) -> Path:
    """``path`` relative to the working directory where it lies below it (as the page shows it)."""
    try:
        return path.resolve().relative_to(Path.cwd())
    except ValueError:
        return path


def checkpoint_digest(path: Path) -> str:
    """What a run knows its checkpoint by: a replaced checkpoint is run again."""
    if not path.is_file():
        raise StateError(f"{path}: no such checkpoint file")
    return hashlib.sha256(path.read_bytes()).hexdigest()[:16]


def plan(maml: list[Path], eprop: Path, ages: list[str], backend: str) -> list[Run]:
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


def evaluate_run(
    run: Run,
    *,
    tasks: int,
    trajectories: int,
    maml_seed: int,
    eprop_seed: int,
    backend: str,
    data_dir: str | os.PathLike[str] | None,
) -> dict[str, Any]:
    """One run, as the JSON keeps it."""
    ablation = ABLATIONS[run.ablation]
    age = {"drift_s": AGES_S[run.age], "drift_correct": run.corrected, **ablation.options}
    if run.learner == "maml":
        result = evaluate_checkpoint(
            run.checkpoint,
            backend=backend,
            tasks=tasks,
            seed=maml_seed,
            backend_config=ablation.backend_options,
            data_dir=data_dir,
            **age,
        )
        return {**result.public(), "checkpoint": str(shown(run.checkpoint))}  # no machine's paths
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


@dataclass
class Results:
    """The finished runs of one report by key (:meth:`Run.key`), and the settings they ran
    with."""

    ages: list[str]
    backend: str
    tasks: int
    trajectories: int
    maml_seed: int
    eprop_seed: int
    digests: dict[Path, str]
    done: dict[str, dict[str, Any]] = field(default_factory=dict)

    def key(self, run: Run) -> str:
        count, seed = (
            (self.tasks, self.maml_seed)
            if run.learner == "maml"
            else (self.trajectories, self.eprop_seed)
        )
        return run.key(self.digests[run.checkpoint], count, seed, self.backend)

    def rows(
        self, learner: str, path: Path, corrected: bool, ablation: str = "none"
    ) -> list[tuple[str, dict[str, Any]]]:
        """(age, result) over the ages; age 0 (never corrected) stands in both columns."""
        found = []
        for age in self.ages:
            c = corrected and AGES_S[age] > 0
            key = self.key(Run(learner, path, age, c, ablation))
            if key in self.done:
                found.append((age, self.done[key]))
        return found


def run_missing(
    runs: list[Run],
    results: Results,
    saved: dict[str, dict[str, Any]],
    path: Path,
    data_dir: str | os.PathLike[str] | None,
) -> None:
    """Evaluate every run not in ``saved``, writing ``saved`` to ``path`` after each; every run
    then goes into ``results``."""
    for run in runs:
        key = results.key(run)
        if key not in saved:
            log.info(
                "drift_run",
                learner=run.learner,
                age=run.age,
                corrected=run.corrected,
                ablation=run.ablation,
                checkpoint=str(run.checkpoint),
            )
            saved[key] = evaluate_run(
                run,
                tasks=results.tasks,
                trajectories=results.trajectories,
                maml_seed=results.maml_seed,
                eprop_seed=results.eprop_seed,
                backend=results.backend,
                data_dir=data_dir,
            )
            atomic_write_bytes(path, json.dumps({"runs": saved}, indent=1).encode())
        results.done[key] = saved[key]
