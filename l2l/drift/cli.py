"""``l2l drift report``."""

from __future__ import annotations

import argparse
from pathlib import Path

import torch

from l2l.drift import AGES_S
from l2l.eprop.task import MAX_TRAJECTORIES
from l2l.omniglot.tasks import MAX_TASKS
from nmhw.cli.arguments import INPUT_FILE, output_file
from nmhw.cli.numbers import SEED, THREADS, count


def register(sub: argparse._SubParsersAction) -> None:
    drift = sub.add_parser("drift", help="learning on an aged chip (drift and its correction)")
    cmds = drift.add_subparsers(dest="drift_command", required=True, metavar="COMMAND")
    r = cmds.add_parser(
        "report", help="write docs/results-drift.md: learning against the chip's age"
    )
    r.add_argument(
        "--out",
        type=output_file("the report", "results-drift.md"),
        default=Path("docs/results-drift.md"),
    )
    r.add_argument(
        "--maml-checkpoints",
        type=Path,
        nargs="+",
        help="default: the bundled 32bit-noise and 4bit-noise models",
    )
    r.add_argument("--eprop-checkpoint", type=Path, help="default: the bundled e-prop model")
    r.add_argument("--backend", default="pcm", help="NAME or NAME:KEY=VALUE,... (pcm)")
    r.add_argument("--ages", nargs="+", choices=list(AGES_S), help="default: all")
    r.add_argument("--tasks", type=count(MAX_TASKS), default=100, help="MAML test tasks (100)")
    r.add_argument(
        "--trajectories",
        type=count(MAX_TRAJECTORIES),
        default=32,
        help="e-prop held-out targets (32)",
    )
    r.add_argument("--maml-seed", type=SEED, default=0)
    r.add_argument("--eprop-seed", type=SEED, default=7)
    r.add_argument("--data-dir", type=Path)
    r.add_argument(
        "--reuse",
        action="store_true",
        help="keep the runs already in the page's JSON (same settings and checkpoint)",
    )
    r.add_argument(
        "--benchmark", type=INPUT_FILE, help="quote this saved output of benchmarks/bench_drift.py"
    )
    r.add_argument("--threads", type=THREADS)
    r.set_defaults(func=run_report)


def run_report(args: argparse.Namespace) -> int:
    from l2l.drift.report import write_report

    if args.threads:
        torch.set_num_threads(args.threads)
    path = write_report(
        args.out,
        maml_checkpoints=args.maml_checkpoints,
        eprop_checkpoint=args.eprop_checkpoint,
        backend=args.backend,
        ages=args.ages,
        tasks=args.tasks,
        trajectories=args.trajectories,
        maml_seed=args.maml_seed,
        eprop_seed=args.eprop_seed,
        data_dir=args.data_dir,
        reuse=args.reuse,
        benchmark=args.benchmark,
    )
    print(f"wrote {path}")
    return 0
