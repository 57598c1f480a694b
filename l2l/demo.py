"""The demo: the bundled meta-trained models adapting on a backend, next to software.

Few-shot Omniglot (MAML: 4 on-chip delta-rule updates of the dense head) and one-shot robot-arm
control (natural e-prop: one on-chip update of the trainee), each evaluated on the software
reference (``ideal`` cores; plain software for e-prop) and on the chosen backend. ``l2l demo``
(:mod:`l2l.cli.demo`) prints the results as tables.
"""

from __future__ import annotations

import os
import time
from collections.abc import Callable
from typing import Any

from l2l.eprop import evaluate as eprop
from l2l.eprop.checkpoint import BUNDLED, read_checkpoint
from l2l.maml import evaluate as maml
from nmhw.registry import BackendSpec


def run_demo(
    backend: str = "pcm",
    *,
    tasks: int = 100,
    trajectories: int = 4,
    seed: int = 0,
    data_dir: str | os.PathLike[str] | None = None,
    maml_checkpoint: str | os.PathLike[str] | None = None,
    eprop_checkpoint: str | os.PathLike[str] | None = None,
    on_run: Callable[[str, str], None] | None = None,
) -> dict[str, Any]:
    """Both learners on the reference and on ``backend`` (``NAME`` or ``NAME:KEY=VALUE,...``):
    ``{"maml": {spec: result}, "eprop": {spec: summary}, "wall_s": seconds}``, each learner's
    runs in that order. ``on_run(learner, spec)`` is told of each run as it starts."""
    started = time.perf_counter()
    maml.load_meta_trained(maml_checkpoint)  # a bad file fails now, not after the MAML half
    read_checkpoint(eprop_checkpoint if eprop_checkpoint is not None else BUNDLED)
    results: dict[str, Any] = {"maml": {}, "eprop": {}}
    for spec in dict.fromkeys(["ideal", backend]):
        name, config = BackendSpec.parse(spec)
        if on_run is not None:
            on_run("maml", spec)
        r = maml.evaluate_checkpoint(
            maml_checkpoint,
            backend=name,
            backend_config=config,
            tasks=tasks,
            seed=seed,
            data_dir=data_dir,
        )
        results["maml"][spec] = r.public()
    for spec in dict.fromkeys([eprop.SOFTWARE, backend]):
        name, config = BackendSpec.parse(spec)
        if on_run is not None:
            on_run("eprop", spec)
        r = eprop.evaluate(
            name,
            backend_config=config,
            checkpoint=eprop_checkpoint,
            trajectories=trajectories,
            seed=1234 + seed,
        )
        results["eprop"][spec] = r.summary()
    results["wall_s"] = round(time.perf_counter() - started, 1)
    return results
