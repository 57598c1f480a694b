"""``l2l eprop train | bundle | evaluate | report``."""

from __future__ import annotations

import argparse
import json

import torch

from l2l.drift import add_age_options


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("eprop", help="natural e-prop: one-shot robot-arm learning (SPEC §4)")
    commands = parser.add_subparsers(dest="eprop_command", required=True, metavar="COMMAND")

    train = commands.add_parser("train", help="meta-train the LSG and the trainee (resumable)")
    train.add_argument("--run-dir", default="runs/eprop", help="checkpoint directory (resumes from it)")
    # Unset options come from the run's checkpoint when it resumes, else from TrainConfig (SPEC §4).
    train.add_argument("--iterations", type=int, help="total outer iterations (100,000)")
    train.add_argument("--batch", type=int, help="trajectories per iteration (90)")
    train.add_argument("--lr", type=float, help="Adam learning rate before its decay (1.5e-3)")
    train.add_argument("--seed", type=int, help="(0)")
    train.add_argument("--encoding", choices=["onehot", "binary"], help="target position code for the LSG (onehot)")
    train.add_argument("--checkpoint-every-s", type=float, help="(180)")
    train.add_argument("--init-from", help="start from this checkpoint or bundle (when run-dir has none)")
    train.add_argument("--bundle", help="also write the shippable bundle here at the end")
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    _common(train)
    train.set_defaults(func=_train)

    pack = commands.add_parser("bundle", help="write a run's latest checkpoint as the shippable bundle (< 5 MB, without Adam moments)")
    pack.add_argument("--run-dir", default="runs/eprop")
    pack.add_argument("--output", default=None, help="default: the package's bundled checkpoint")
    pack.set_defaults(func=_bundle)

    evaluate = commands.add_parser("evaluate", help="one-shot learning of held-out targets on a backend")
    evaluate.add_argument("--backend", default="ideal",
                          help="'software', or a registered backend: NAME or NAME:KEY=VALUE,... (backend options)")
    evaluate.add_argument("--checkpoint", help="checkpoint or bundle (default: the bundled one)")
    evaluate.add_argument("--trajectories", type=int, default=16)
    evaluate.add_argument("--seed", type=int, default=1234, help="seeds the test targets and the cores")
    evaluate.add_argument("--json", action="store_true", help="print the results as JSON")
    add_age_options(evaluate)
    _common(evaluate)
    evaluate.set_defaults(func=_evaluate)

    report = commands.add_parser("report", help="write docs/results-eprop.md and its figures")
    report.add_argument("--checkpoint", help="checkpoint or bundle (default: the bundled one)")
    report.add_argument("--backends", nargs="+", default=None,
                        help="backends to compare, NAME or NAME:KEY=VALUE,... (default: all registered)")
    report.add_argument("--trajectories", type=int, default=16)
    report.add_argument("--seed", type=int, default=1234)
    report.add_argument("--output", default="docs/results-eprop.md")
    report.add_argument("--benchmark", help="quote this saved output of benchmarks/bench_eprop.py")
    _common(report)
    report.set_defaults(func=_report)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument("--device", default="cpu", help="torch device for the software networks")
    parser.add_argument("--threads", type=int, default=None, help="torch CPU threads")


def _threads(args: argparse.Namespace) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)


def _train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from l2l.eprop.checkpoint import bundle, read_checkpoint
    from l2l.eprop.train import TrainConfig, train

    _threads(args)
    resume = Path(args.run_dir) / "checkpoint.pt"
    base = read_checkpoint(resume)["config"] if resume.is_file() else {}
    given = {k: getattr(args, k) for k in ("iterations", "batch", "lr", "seed", "checkpoint_every_s")
             if getattr(args, k) is not None}
    if args.encoding is not None:
        given["task"] = {**base.get("task", {}), "encoding": args.encoding}
    config = TrainConfig(**{**base, **given})
    state = train(config, args.run_dir, device=args.device, init_from=args.init_from,
                  progress=not args.no_progress, command=args.command_line)
    if args.bundle and state["iteration"] >= config.iterations:
        bundle(state, args.bundle)
    return 0


def _bundle(args: argparse.Namespace) -> int:
    from pathlib import Path

    from l2l.eprop.checkpoint import BUNDLED, bundle, read_checkpoint

    state = read_checkpoint(Path(args.run_dir) / "checkpoint.pt")
    path = bundle(state, args.output or BUNDLED)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, iteration {state['iteration']})")
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from l2l.eprop.evaluate import evaluate, format_result

    _threads(args)
    result = evaluate(args.backend, checkpoint=args.checkpoint, trajectories=args.trajectories,
                      seed=args.seed, device=args.device, drift_s=args.drift_s,
                      drift_correct=args.drift_correct)
    print(json.dumps(result.summary(), indent=2) if args.json else format_result(result))
    return 0


def _report(args: argparse.Namespace) -> int:
    from l2l.eprop.report import write_report

    _threads(args)
    path = write_report(args.output, checkpoint=args.checkpoint, backends=args.backends,
                        trajectories=args.trajectories, seed=args.seed, device=args.device,
                        benchmark=args.benchmark)
    print(f"wrote {path}")
    return 0
