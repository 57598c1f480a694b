"""What output-gain calibration costs a deployment, and what it buys, side by side.

    python benchmarks/bench_calibration.py [--models omniglot vgg] [--repeats 3]
        [--baseline DIR] [--backend pcm] [--threads 1]

For each model — the study's Omniglot CNN (2 cores) and a VGG-style CNN (3 × 32 × 32 inputs,
five 3×3 convs of 64–256 channels and a dense head: 557,898 cells on 11 cores) — it times
``nmhw.deploy`` on a batch of 32 uniform [0, 1) inputs (the ``nmhw deploy`` default) without and
with output calibration, then also the first forward pass of a held-out batch of 32 (a core's
first MVMs set it up: ``pcm`` draws its read-noise table, which calibration otherwise pays), and
measures the output's relative error against software on that batch. Ratios are medians of
each process's with / without. Each measurement runs in a fresh process, after an untimed warm-up
deployment (numba compiles its kernels once per process). With ``--baseline DIR``, a source tree
of another revision (``git archive REV | tar -x -C DIR``), the same measurements run there too,
the two trees taking turns, so load on the machine hits both alike; medians are printed.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import statistics
import subprocess
import sys
from pathlib import Path

HERE = Path(__file__).resolve().parents[1]
BATCH = 32


def vgg_style():
    """A VGG-style CNN for 3 × 32 × 32 images (built here so the benchmark needs no download)."""
    from torch import nn

    channels = [3, 64, 64, 128, 128, 256]
    layers: list[nn.Module] = []
    for i in range(5):
        layers += [nn.Conv2d(channels[i], channels[i + 1], 3, padding=1), nn.ReLU()]
        if i in (1, 3):
            layers.append(nn.MaxPool2d(2))
    return nn.Sequential(*layers, nn.AdaptiveAvgPool2d(1), nn.Flatten(), nn.Linear(256, 10))


MODELS = {"omniglot": ((1, 28, 28), 2), "vgg": ((3, 32, 32), 11)}
"""Model name → (input shape, cores)."""


def measure(model_name: str, backend: str, seed: int, threads: int) -> dict[str, float]:
    """One process's figures: deploy seconds and output error, without and with output gains."""
    import time

    import torch

    from l2l.models import omniglot_cnn
    from nmhw.deploy import deploy

    torch.set_num_threads(threads)
    shape, cores = MODELS[model_name]
    torch.manual_seed(seed)
    model = (omniglot_cnn() if model_name == "omniglot" else vgg_style()).eval()
    g = torch.Generator().manual_seed(seed)
    batch, held_out = torch.rand(BATCH, *shape, generator=g), torch.rand(BATCH, *shape, generator=g)
    warm = torch.nn.Linear(300, 10)
    deploy(warm, backend=backend, cores=1, calibration=torch.rand(64, 300)).close()
    out = {}
    for label, gains in (("without", False), ("with", True)):
        start = time.perf_counter()
        chip = deploy(
            model,
            backend=backend,
            cores=cores,
            seed=seed,
            calibration=batch,
            calibrate_outputs=gains,
        )
        out[f"{label}_s"] = time.perf_counter() - start
        with torch.no_grad():
            chip(held_out)  # a core's first MVMs set it up (pcm: its read-noise table)
        out[f"{label}_first_s"] = time.perf_counter() - start
        out[f"{label}_error"] = chip.verify(model, held_out).relative_error
        chip.close()
    return out


def run_in(tree: Path, model: str, args: argparse.Namespace) -> dict[str, float]:
    """:func:`measure` in a fresh process importing nmhw (and l2l, backends) from ``tree``."""
    env = {**os.environ, "PYTHONPATH": str(tree), "OMP_NUM_THREADS": str(args.threads)}
    cmd = [
        sys.executable,
        str(Path(__file__).resolve()),
        "--worker",
        model,
        "--backend",
        args.backend,
        "--seed",
        str(args.seed),
        "--threads",
        str(args.threads),
    ]
    done = subprocess.run(cmd, env=env, cwd=tree, capture_output=True, text=True, check=False)
    if done.returncode:
        raise SystemExit(f"measurement in {tree} failed:\n{done.stderr[-2000:]}")
    return json.loads(done.stdout.strip().splitlines()[-1])


def main() -> None:
    p = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    p.add_argument("--models", nargs="+", choices=list(MODELS), default=list(MODELS))
    p.add_argument("--repeats", type=int, default=3, help="processes per model and tree")
    p.add_argument("--baseline", type=Path, help="source tree of the revision to compare with")
    p.add_argument("--backend", default="pcm")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--worker", help=argparse.SUPPRESS)
    args = p.parse_args()
    if args.worker:
        print(json.dumps(measure(args.worker, args.backend, args.seed, args.threads)))
        return
    trees = {"this tree": HERE, **({"baseline": args.baseline.resolve()} if args.baseline else {})}
    import torch

    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, {args.threads} torch thread(s), "
        f"torch {torch.__version__}; backend {args.backend}, batch {BATCH}, seed {args.seed}, "
        f"{args.repeats} process(es) per row; medians"
    )
    print(f"{'':20} {'deploy':^27} {'deploy + first forward':^27} {'output error':^24}")
    print(
        f"{'model':9} {'tree':10} {'without':>9} {'with':>9} {'ratio':>7} "
        f"{'without':>9} {'with':>9} {'ratio':>7} {'without':>11} {'with':>11}"
    )
    for model in args.models:
        runs: dict[str, list[dict[str, float]]] = {name: [] for name in trees}
        for _ in range(args.repeats):
            for name, tree in trees.items():
                runs[name].append(run_in(tree, model, args))
        for name, results in runs.items():
            m = {k: statistics.median(r[k] for r in results) for k in results[0]}
            ratio, first = (
                statistics.median(r[f"with{k}"] / r[f"without{k}"] for r in results)
                for k in ("_s", "_first_s")
            )
            print(
                f"{model:9} {name:10} {m['without_s']:8.2f}s {m['with_s']:8.2f}s {ratio:6.2f}x "
                f"{m['without_first_s']:8.2f}s {m['with_first_s']:8.2f}s {first:6.2f}x "
                f"{m['without_error']:11.4f} {m['with_error']:11.4f}"
            )


if __name__ == "__main__":
    main()
