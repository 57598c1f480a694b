"""``l2l eprop train | bundle | evaluate | report``."""

from __future__ import annotations

import argparse
import json

import torch

from l2l.drift import add_age_options
from l2l.eprop.checkpoint import RECIPE_FIELDS
from l2l.eprop.evaluate import GATE_TRAJECTORIES
from l2l.eprop.task import MAX_TRAJECTORIES
from nmhw.cli.arguments import DEVICE, INPUT_FILE, output_file
from nmhw.cli.numbers import SEED, THREADS, count, integer
from nmhw.cli.options import add_backend_options, backend_config


def register(sub: argparse._SubParsersAction) -> None:
    parser = sub.add_parser("eprop", help="natural e-prop: one-shot robot-arm learning (SPEC §4)")
    commands = parser.add_subparsers(dest="eprop_command", required=True, metavar="COMMAND")

    train = commands.add_parser("train", help="meta-train the LSG and the trainee (resumable)")
    train.add_argument(
        "--run-dir", default="runs/eprop", help="checkpoint directory (resumes from it)"
    )
    # Unset options come from the run's checkpoint when it resumes, else from TrainConfig (SPEC §4).
    train.add_argument("--iterations", type=int, help="total outer iterations (100,000)")
    train.add_argument(
        "--batch", type=count(MAX_TRAJECTORIES), help="trajectories per iteration (90)"
    )
    train.add_argument(
        "--lr",
        type=float,
        help=(
            "Adam's learning rate from this run's first iteration on, decaying from there (1.5e-3)"
        ),
    )
    train.add_argument("--lr-decay-every", type=int, help="iterations between ×0.99 decays (500)")
    train.add_argument("--seed", type=SEED, help="(0)")
    train.add_argument(
        "--encoding",
        choices=["onehot", "binary"],
        help="target position code for the LSG (binary, the authors')",
    )
    train.add_argument("--steps", type=int, help="1 ms steps per run (249, the authors')")
    flag = argparse.BooleanOptionalAction
    train.add_argument(
        "--threshold-gradient",
        action=flag,
        dest="alif_threshold_gradient",
        help="let the spike's gradient reach the LSG's adaptive thresholds (off, the authors')",
    )
    train.add_argument(
        "--lsg-readout-init",
        choices=["normal", "glorot_uniform"],
        help="the LSG readout's initialisation, for a fresh run (glorot_uniform, the authors')",
    )
    train.add_argument(
        "--clamp-angles",
        action=flag,
        dest="clamp_angles_in_loss",
        help="clip predicted angles at the joint limits in the loss (off, the authors')",
    )
    train.add_argument("--adam-eps", type=float, help="Adam's ε (1e-7, the authors')")
    train.add_argument(
        "--bf16-backward",
        action=flag,
        help="the LSG's backward recurrence in bfloat16: faster with AMX, not exact (off)",
    )
    train.add_argument("--checkpoint-every-s", type=float, help="(180)")
    train.add_argument(
        "--val-every",
        type=integer(0, 10**9),
        help="iterations between validations on fixed targets, in the history (250; 0: never)",
    )
    train.add_argument(
        "--val-trajectories", type=count(MAX_TRAJECTORIES), help="the validation's targets (64)"
    )
    train.add_argument(
        "--bf16-moments",
        action=flag,
        help="save Adam's moments in bfloat16: a checkpoint under 10 MB to commit (off)",
    )
    train.add_argument(
        "--weight-average-decay",
        type=float,
        help="a running average of the weights (the mean since it started, up to about "
        "1/(1 - decay) iterations), validated beside them; `l2l eprop bundle --best` ships "
        "whichever validates better (0.9995; 0: none)",
    )
    train.add_argument(
        "--init-from", help="start from this checkpoint or bundle (when run-dir has none)"
    )
    train.add_argument(
        "--bundle",
        type=output_file("the bundle", "eprop.pt"),
        help="also write the shippable bundle here at the end",
    )
    train.add_argument("--no-progress", action="store_true", help="no progress bar")
    _common(train)
    train.set_defaults(func=_train)

    pack = commands.add_parser(
        "bundle",
        help=(
            "write a run's latest checkpoint as the shippable bundle (< 5 MB, without Adam moments)"
        ),
    )
    pack.add_argument("--run-dir", default="runs/eprop")
    pack.add_argument(
        "--output",
        type=output_file("the bundle", "eprop.pt"),
        help="default: the package's bundled checkpoint",
    )
    which = pack.add_mutually_exclusive_group()
    which.add_argument(
        "--best",
        action="store_true",
        help="the run's weights of lowest validation loss (best.pt) instead of its latest",
    )
    which.add_argument(
        "--average",
        action="store_true",
        help="the running average of its weights at its latest checkpoint",
    )
    pack.set_defaults(func=_bundle)

    imp = commands.add_parser(
        "import", help="the authors' released weights (their pickle) as a bundle"
    )
    imp.add_argument(
        "file", help="the authors' pretrained-weights.pickle (read without unpickling code)"
    )
    imp.add_argument(
        "--out",
        type=output_file("the bundle", "eprop.pt"),
        required=True,
        help="where to write the bundle (.pt, with .json beside it)",
    )
    imp.set_defaults(func=_import)

    info = commands.add_parser(
        "info", help="what a checkpoint or bundle holds: recipe, iterations, rate, source"
    )
    info.add_argument(
        "checkpoint", nargs="?", help="checkpoint or bundle (default: the bundled one)"
    )
    info.add_argument("--json", action="store_true", help="print it as JSON")
    info.set_defaults(func=_info)

    evaluate = commands.add_parser(
        "evaluate", help="one-shot learning of held-out targets on a backend"
    )
    evaluate.add_argument(
        "--backend",
        default="ideal",
        help="'software', or a registered backend: NAME or NAME:KEY=VALUE,... (backend options)",
    )
    evaluate.add_argument("--checkpoint", help="checkpoint or bundle (default: the bundled one)")
    evaluate.add_argument("--trajectories", type=count(MAX_TRAJECTORIES), default=16)
    evaluate.add_argument(
        "--seed", type=SEED, default=1234, help="seeds the test targets and the cores"
    )
    evaluate.add_argument("--json", action="store_true", help="print the results as JSON")
    add_backend_options(evaluate)
    add_age_options(evaluate)
    _common(evaluate)
    evaluate.set_defaults(func=_evaluate)

    report = commands.add_parser("report", help="write docs/results-eprop.md and its figures")
    report.add_argument(
        "--checkpoint", type=INPUT_FILE, help="checkpoint or bundle (default: the bundled one)"
    )
    report.add_argument(
        "--backends",
        nargs="+",
        default=None,
        help="backends to compare, NAME or NAME:KEY=VALUE,... (default: all registered)",
    )
    report.add_argument(
        "--trajectories",
        type=count(MAX_TRAJECTORIES),
        default=GATE_TRAJECTORIES,
        help=f"held-out targets ({GATE_TRAJECTORIES}, those a new bundle must win on)",
    )
    report.add_argument("--seed", type=SEED, default=1234)
    report.add_argument(
        "--output",
        type=output_file("the report", "results-eprop.md"),
        default="docs/results-eprop.md",
    )
    report.add_argument(
        "--benchmark", type=INPUT_FILE, help="quote this saved output of benchmarks/bench_eprop.py"
    )
    report.add_argument(
        "--study",
        type=INPUT_FILE,
        help="also evaluate the study-schedule run's checkpoint (runs/eprop-study/checkpoint.pt)",
    )
    report.add_argument(
        "--authors",
        type=INPUT_FILE,
        help="also evaluate this bundle of the authors' weights (l2l eprop import)",
    )
    report.add_argument(
        "--authors-trajectories",
        type=count(MAX_TRAJECTORIES),
        default=256,
        help="held-out targets for the authors' weights (256; their figures need ≥ 64)",
    )
    report.add_argument(
        "--authors-code",
        type=INPUT_FILE,
        help="quote this saved output of benchmarks/eprop_authors_code.py compare",
    )
    report.add_argument(
        "--recipes", type=INPUT_FILE, help="quote this saved output of benchmarks/eprop_recipes.py"
    )
    _common(report)
    report.set_defaults(func=_report)


def _common(parser: argparse.ArgumentParser) -> None:
    parser.add_argument(
        "--device", type=DEVICE, default="cpu", help="torch device for the software networks"
    )
    parser.add_argument("--threads", type=THREADS, default=None, help="torch CPU threads")


def _threads(args: argparse.Namespace) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)


def _train(args: argparse.Namespace) -> int:
    from pathlib import Path

    from l2l.cli.progress import progress_bar
    from l2l.eprop.checkpoint import LEGACY_RECIPE, read_checkpoint
    from l2l.eprop.train import TrainConfig, train

    _threads(args)
    resume = Path(args.run_dir) / "checkpoint.pt"
    base = read_checkpoint(resume)["config"] if resume.is_file() else {}
    given = {k: getattr(args, k) for k in CONFIG_OPTIONS if getattr(args, k) is not None}
    task = {k: getattr(args, k) for k in ("encoding", "steps") if getattr(args, k) is not None}
    if task:
        given["task"] = {**base.get("task", TrainConfig().task.model_dump()), **task}
    if given.get("lr", base.get("lr")) != base.get(
        "lr"
    ):  # a new rate holds from where this run starts
        given["lr_from_iteration"] = None
    config = TrainConfig(**{**(LEGACY_RECIPE if base else {}), **base, **given})
    with progress_bar("e-prop meta-training", enabled=not args.no_progress) as on_progress:
        train(
            config,
            args.run_dir,
            device=args.device,
            init_from=args.init_from,
            on_progress=on_progress,
            command=args.command_line,
            bundle_to=args.bundle,
        )
    return 0


CONFIG_OPTIONS = (
    "iterations",
    "batch",
    "lr",
    "lr_decay_every",
    "seed",
    "checkpoint_every_s",
    "val_every",
    "val_trajectories",
    "weight_average_decay",
    *RECIPE_FIELDS,
)
"""The train options that map one to one onto TrainConfig fields."""


def _bundle(args: argparse.Namespace) -> int:
    from pathlib import Path

    from l2l.eprop.averaging import averaged
    from l2l.eprop.checkpoint import BUNDLED, bundle, read_checkpoint
    from l2l.eprop.train import BEST

    source = Path(args.run_dir) / (BEST if args.best else "checkpoint.pt")
    if args.best and not source.is_file():
        raise FileNotFoundError(
            f"{source}: no validated weights here (the run validates every --val-every "
            "iterations; best.pt stays on the machine that wrote it)"
        )
    state = read_checkpoint(source)
    if args.average:
        state = averaged(state, source)
    path = bundle(state, args.output or BUNDLED)
    print(f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB, iteration {state['iteration']})")
    return 0


def _import(args: argparse.Namespace) -> int:
    from l2l.eprop.authors import import_authors

    path = import_authors(args.file, args.out, command=args.command_line)
    print(
        f"wrote {path} ({path.stat().st_size / 1e6:.1f} MB): "
        "the authors' weights, binary code, 249 steps"
    )
    return 0


def _info(args: argparse.Namespace) -> int:
    from l2l.eprop.checkpoint import BUNDLED, describe, read_checkpoint

    facts = describe(read_checkpoint(args.checkpoint or BUNDLED))
    print(
        json.dumps(facts, indent=2)
        if args.json
        else "\n".join(f"{k}: {v}" for k, v in facts.items())
    )
    return 0


def _evaluate(args: argparse.Namespace) -> int:
    from l2l.eprop.evaluate import SOFTWARE, evaluate, format_result

    _threads(args)
    chip_options = backend_config(args, {})
    if args.backend == SOFTWARE and (args.drift_s or not args.drift_correct or chip_options):
        raise ValueError(
            "--backend software runs no chip: drop the chip's options (--drift-s, "
            "--no-drift-correct, --backend-option), or name a backend such as pcm"
        )
    result = evaluate(
        args.backend,
        checkpoint=args.checkpoint,
        trajectories=args.trajectories,
        seed=args.seed,
        device=args.device,
        backend_config=chip_options,
        drift_s=args.drift_s,
        drift_correct=args.drift_correct,
    )
    print(json.dumps(result.summary(), indent=2) if args.json else format_result(result))
    return 0


def _report(args: argparse.Namespace) -> int:
    from l2l.eprop.report import write_report

    if args.authors_code and not args.authors:
        raise ValueError(
            "--authors-code quotes a comparison of the authors' weights: add --authors"
        )
    _threads(args)
    path = write_report(
        args.output,
        checkpoint=args.checkpoint,
        backends=args.backends,
        trajectories=args.trajectories,
        seed=args.seed,
        device=args.device,
        benchmark=args.benchmark,
        study=args.study,
        authors=args.authors,
        authors_trajectories=args.authors_trajectories,
        authors_code=args.authors_code,
        recipes=args.recipes,
    )
    print(f"wrote {path}")
    return 0
