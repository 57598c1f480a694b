"""A year-old MAML evaluation on ``pcm`` against a fresh one, measured side by side.

    NMHW_DATA_DIR=... python benchmarks/bench_drift.py [--tasks 5] [--repeats 3] [--threads 1]

Prints the median wall time of ``evaluate_on_backend`` (deploy, then ``--tasks`` tasks of 4
updates) on a fresh chip, on a chip aged a year and drift-corrected, and on one aged a year
uncorrected, with their ratios to fresh; and the median time of ``DeployedChip.age`` itself (a
year, with ``drift_correct()``) on the deployed 2-core chip. Aging is a clock: every device's
drift is one vectorised expression of its age, evaluated when the array is next read, so an
aged evaluation should cost what a fresh one does plus the correction's calibration MVMs.
The evaluations take seconds each, so the variants simply take turns, repeat after repeat
(``timing.block_medians`` blocks of ten would take minutes).
"""

from __future__ import annotations

import argparse
import os
import statistics
import time

import torch

from l2l.maml.evaluate import evaluate_on_backend, load_meta_trained, omniglot_test_tasks
from nmhw.constants import DEFAULT_CORES
from nmhw.deploy import deploy

YEAR_S = 365 * 86400.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--tasks", type=int, default=5)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--threads", type=int, default=1)
    args = ap.parse_args()
    torch.set_num_threads(args.threads)
    meta = load_meta_trained()
    batch, calibration = omniglot_test_tasks(args.tasks, seed=0, split=meta.config["split"])
    variants = {
        "fresh": (0.0, True),
        "1 year, corrected": (YEAR_S, True),
        "1 year, not corrected": (YEAR_S, False),
    }
    times: dict[str, list[float]] = {name: [] for name in variants}
    aging: list[float] = []

    def run(drift_s: float, correct: bool) -> None:
        evaluate_on_backend(
            meta.model,
            batch,
            backend="pcm",
            inner_steps=meta.config["inner_steps"],
            inner_lr=meta.config["inner_lr"],
            calibration=calibration,
            drift_s=drift_s,
            drift_correct=correct,
        )

    run(YEAR_S, True)  # untimed: compiles the kernels, fills the caches
    for _ in range(args.repeats):
        for name, (drift_s, correct) in variants.items():
            t0 = time.perf_counter()
            run(drift_s, correct)
            times[name].append(time.perf_counter() - t0)
        chip = deploy(
            meta.model, backend="pcm", cores=DEFAULT_CORES, seed=0, calibration=calibration
        )
        t0 = time.perf_counter()
        chip.age(YEAR_S)
        aging.append(time.perf_counter() - t0)
        chip.close()
    medians = {name: statistics.median(t) for name, t in times.items()}
    print(
        f"torch {torch.__version__}, {torch.get_num_threads()} thread(s), bundled 32-bit + noise "
        f"model, {args.tasks} tasks, pcm on {DEFAULT_CORES} cores, median of {args.repeats}; "
        f"load average {os.getloadavg()[0]:.1f} at the end (others' jobs share the machine)"
    )
    print("| evaluation | wall time | ratio to fresh |")
    print("|---|---:|---:|")
    for name, t in medians.items():
        print(f"| {name} | {t:.2f} s | {t / medians['fresh']:.2f}× |")
    print(
        f"DeployedChip.age(1 year) with drift_correct(), {DEFAULT_CORES} cores of 256 × 256 "
        f"(4 devices a cell): median {statistics.median(aging) * 1e3:.0f} ms"
    )


if __name__ == "__main__":
    main()
