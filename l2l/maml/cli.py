"""``l2l maml train | evaluate | info | report``."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch

from l2l.drift import add_age_options
from l2l.maml.quantize import ROUNDINGS
from l2l.omniglot.data import DATA_DIR_HELP
from l2l.omniglot.tasks import DRAWS, MAX_TASKS
from nmhw.cli.app import json_text
from nmhw.cli.arguments import DEVICE, INPUT_FILE, output_file
from nmhw.cli.numbers import MAX_CORES, SEED, THREADS, count, integer, positive_number
from nmhw.cli.options import add_backend_options, backend_config, deploy_flag_hints
from nmhw.logs import get_logger
from nmhw.registry import BackendSpec

log = get_logger(__name__)

CPU_TASK_CHUNK = 4
"""Tasks per conv-body call on CPU: the fastest in ``benchmarks/bench_maml.py`` on the dev machine
(one call for the whole meta-batch overflows the cache; results are the same either way)."""
WEEK_S = 7 * 86400.0
"""The longest wait between checkpoints a run may ask for."""

TRAIN_FIELDS = (
    "bits", "weight_noise", "iterations", "meta_batch", "ways", "shots", "queries", "inner_steps",
    "inner_lr", "meta_lr", "first_order", "adapt", "split", "seed", "val_every", "val_tasks",
)  # fmt: skip


def register(sub: argparse._SubParsersAction) -> None:
    maml = sub.add_parser("maml", help="MAML few-shot Omniglot", description=__doc__)
    cmds = maml.add_subparsers(dest="maml_command", required=True, metavar="COMMAND")

    t = cmds.add_parser("train", help="meta-train (resumes from OUT/checkpoint.pt if present)")
    t.add_argument("--out", type=Path, help="run folder (default runs/maml-<bits>bit)")
    start = t.add_mutually_exclusive_group()  # --resume continues a run, --init-from starts one
    start.add_argument(
        "--resume", type=INPUT_FILE, help="start from this checkpoint instead of OUT/checkpoint.pt"
    )
    start.add_argument(
        "--init-from",
        type=Path,
        help="a fresh run starts from this checkpoint's weights (fine-tuning; a 4-bit run from a "
        "float model lays its convs onto the 4-bit grid first); ignored once OUT has a checkpoint",
    )
    t.add_argument("--bits", type=int, choices=[32, 4])
    t.add_argument(
        "--weight-noise",
        type=float,
        help="hardware-aware training: σ of forward-pass weight noise relative to each output "
        "channel's max|w| (0 = off; a resume may change it, e.g. to fine-tune for pcm)",
    )
    t.add_argument("--iterations", type=int, help="train until this many meta-iterations (30,000)")
    t.add_argument("--meta-batch", type=int, help="tasks per meta-iteration (40)")
    t.add_argument("--ways", type=int)
    t.add_argument("--shots", type=int)
    t.add_argument("--queries", type=int)
    t.add_argument("--inner-steps", type=int, help="inner SGD steps n (4)")
    t.add_argument("--inner-lr", type=float, help="inner learning rate α (0.1)")
    t.add_argument("--meta-lr", type=float, help="Adam learning rate β (0.001)")
    t.add_argument("--first-order", action="store_const", const=True, help="first-order MAML")
    t.add_argument("--adapt", help="inner-loop parameters: a submodule ('head') or 'all'")
    t.add_argument("--split", choices=["background", "finn"])
    t.add_argument("--seed", type=SEED)
    t.add_argument("--val-every", type=int, help="iterations between validations (250; 0 = never)")
    t.add_argument("--val-tasks", type=int)
    t.add_argument("--checkpoint-every-s", type=positive_number(WEEK_S), default=180.0)
    t.add_argument(
        "--device", type=DEVICE, default="cpu", help="cpu or cuda (cuda:LOCAL_RANK under torchrun)"
    )
    t.add_argument("--threads", type=THREADS, help="torch CPU threads per process")
    t.add_argument(
        "--task-chunk",
        type=count(MAX_TASKS),
        help="tasks per conv-body call (default: 4 on CPU, where it measured fastest "
        "(benchmarks/bench_maml.py); all at once on CUDA)",
    )
    t.add_argument("--data-dir", type=Path, help=DATA_DIR_HELP)
    t.add_argument("--no-progress", action="store_true")
    t.set_defaults(func=run_train)

    e = cmds.add_parser("evaluate", help="few-shot adaptation on a backend, through the deploy API")
    e.add_argument(
        "--backend", default="ideal", help="NAME or NAME:KEY=VALUE,... (backend options)"
    )
    e.add_argument("--checkpoint", type=Path, help="default: the bundled 32bit-noise model")
    e.add_argument("--tasks", type=count(MAX_TASKS), default=100)
    e.add_argument("--seed", type=SEED, default=0)
    e.add_argument(
        "--cores", type=count(MAX_CORES), help="cores to deploy onto (default: the deploy default)"
    )
    add_backend_options(e)
    e.add_argument(
        "--rounding",
        choices=ROUNDINGS,
        default="stochastic",
        help="a 4-bit model's weights as programmed: a fresh stochastic rounding each time, "
        "as in meta-training (default), or the nearest 4-bit level",
    )
    add_age_options(e)
    e.add_argument("--data-dir", type=Path, help=DATA_DIR_HELP)
    e.add_argument(
        "--draw",
        choices=DRAWS,
        default="distinct",
        help="test tasks of distinct classes and images (default), or drawn as the "
        "authors' evaluation does, to compare with their figures (SPEC §3a)",
    )
    e.add_argument("--json", action="store_true", help="print the result as JSON")
    e.add_argument("--threads", type=THREADS)
    e.set_defaults(func=run_evaluate)

    i = cmds.add_parser(
        "info", help="what a checkpoint holds: settings, iterations, wall time, commands"
    )
    i.add_argument(
        "checkpoint", type=Path, nargs="?", help="default: the bundled 32bit-noise model"
    )
    i.set_defaults(func=run_info)

    m = cmds.add_parser(
        "import", help="the study authors' released weights (a pickle) as a checkpoint of ours"
    )
    m.add_argument(
        "file", type=Path, help="their pickle (shared/authors-checkpoints/omniglot-maml.pickle)"
    )
    m.add_argument(
        "--out",
        type=output_file("the checkpoint", "maml.pt"),
        required=True,
        help="the checkpoint to write (.pt)",
    )
    m.set_defaults(func=run_import)

    r = cmds.add_parser("report", help="write docs/results-maml.md and its figures")
    r.add_argument(
        "--out",
        type=output_file("the report", "results-maml.md"),
        default=Path("docs/results-maml.md"),
    )
    r.add_argument("--checkpoints", type=Path, nargs="+", help="default: the bundled ones")
    r.add_argument(
        "--backends",
        nargs="+",
        help="NAME or NAME:KEY=VALUE,... each (default: ideal quantized pcm)",
    )
    r.add_argument("--tasks", type=count(MAX_TASKS), default=100)
    r.add_argument(
        "--more-tasks",
        type=integer(0, MAX_TASKS),
        default=0,
        help="also evaluate the first checkpoint, and the first 4-bit one at its nearest levels, "
        "on this many tasks",
    )
    r.add_argument(
        "--more-backends",
        nargs="+",
        default=["ideal", "pcm"],
        help="backend specs for --more-tasks",
    )
    r.add_argument("--seed", type=SEED, default=0)
    r.add_argument("--data-dir", type=Path, help=DATA_DIR_HELP)
    r.add_argument("--threads", type=THREADS)
    r.add_argument(
        "--benchmark", type=INPUT_FILE, help="quote this saved output of benchmarks/bench_maml.py"
    )
    r.add_argument(
        "--authors",
        type=Path,
        help="also evaluate the authors' weights, as written by `l2l maml import`",
    )
    r.add_argument(
        "--authors-tasks", type=count(MAX_TASKS), default=500, help="tasks for --authors"
    )
    r.add_argument(
        "--authors-backends",
        nargs="+",
        help="backend specs for --authors, besides software (which also runs on tasks drawn as "
        "the authors' evaluation draws them); default: pcm pcm:preset=pcmlike",
    )
    r.add_argument(
        "--replot",
        action="store_true",
        help="only redraw the figures drawn from OUT's saved numbers (accuracy, head "
        "histograms), evaluating nothing",
    )
    r.set_defaults(func=run_report)


def _threads(args: argparse.Namespace) -> None:
    if args.threads:
        torch.set_num_threads(args.threads)


def run_train(args: argparse.Namespace) -> int:
    from l2l.cli.progress import progress_bar
    from l2l.maml.train import SEMANTIC_FIELDS, MetaTrainer, TrainConfig, read_maml_checkpoint
    from l2l.omniglot.data import load_omniglot, split_classes
    from l2l.training import Checkpointer, init_distributed

    _threads(args)
    given = {f: getattr(args, f) for f in TRAIN_FIELDS if getattr(args, f) is not None}
    out = args.out or Path(f"runs/maml-{given.get('bits', 32)}bit")
    ctx = init_distributed(args.device)
    checkpointer = Checkpointer(out / "checkpoint.pt", ctx)  # OUT writable, before any work
    resume = args.resume or checkpointer.path
    state = read_maml_checkpoint(resume) if resume.is_file() else None
    source = None
    if state is None and args.init_from is not None:
        source = read_maml_checkpoint(args.init_from)
    base = state["config"] if state is not None else {}
    if source is not None:  # the source's weights keep their meaning
        base = {k: source["config"][k] for k in SEMANTIC_FIELDS if k in source["config"]}
    config = TrainConfig(**{**base, **given})
    device = ctx.device
    train_images, test_images = split_classes(
        load_omniglot(args.data_dir, resize=config.resize), config.split
    )
    trainer = MetaTrainer(
        config,
        train_images,
        test_images,
        device=device,
        ctx=ctx,
        checkpointer=checkpointer,
        command=args.command_line,
        task_chunk=args.task_chunk or (None if device.type == "cuda" else CPU_TASK_CHUNK),
    )
    if state is not None:
        trainer.load_state_dict(state)
        log.info("resumed", path=str(resume), iteration=trainer.iteration)
    elif source is not None:
        trainer.initialize_from(source, str(args.init_from))
        log.info("initialized", path=str(args.init_from), model=trainer.initialized_from["model"])
    description = f"maml {trainer.config.bits}-bit"
    with progress_bar(description, enabled=not args.no_progress) as on_progress:
        trainer.run(checkpoint_every_s=args.checkpoint_every_s, on_progress=on_progress)
    if ctx.is_main:
        print(f"{trainer.iteration} iterations, checkpoint {out / 'checkpoint.pt'}")
    return 0


def run_evaluate(args: argparse.Namespace) -> int:
    from l2l.maml.evaluate import evaluate_checkpoint
    from l2l.maml.result import format_result

    _threads(args)
    backend, options = BackendSpec.parse(args.backend)
    with deploy_flag_hints():
        result = evaluate_checkpoint(
            args.checkpoint,
            backend=backend,
            tasks=args.tasks,
            seed=args.seed,
            cores=args.cores,
            backend_config=backend_config(args, options),
            data_dir=args.data_dir,
            rounding=args.rounding,
            draw=args.draw,
            drift_s=args.drift_s,
            drift_correct=args.drift_correct,
        )
    print(json_text(result.public()) if args.json else format_result(result))
    return 0


def run_info(args: argparse.Namespace) -> int:
    from l2l.maml.evaluate import bundled_checkpoint
    from l2l.maml.train import checkpoint_summary, read_maml_checkpoint

    state = read_maml_checkpoint(args.checkpoint or bundled_checkpoint())
    print(json.dumps(checkpoint_summary(state), indent=2))
    return 0


def run_import(args: argparse.Namespace) -> int:
    from l2l.maml.importer import import_authors_maml
    from nmhw.io import save_state

    state = import_authors_maml(args.file, args.command_line)
    save_state(state, args.out)
    config = state["config"]
    origin = config["imported_from"]
    print(
        f"wrote {args.out}: {origin['file']} (sha256 {origin['sha256'][:12]}…), "
        f"network {config['network']}, resize {config['resize']}"
    )
    return 0


def run_report(args: argparse.Namespace) -> int:
    from l2l.maml.authors_report import AUTHORS_BACKENDS
    from l2l.maml.report import replot, write_report

    if args.replot:
        for path in replot(args.out):
            print(f"wrote {path}")
        return 0
    _threads(args)
    path = write_report(
        args.out,
        checkpoints=args.checkpoints,
        backends=args.backends,
        tasks=args.tasks,
        more_tasks=args.more_tasks,
        more_backends=tuple(args.more_backends),
        seed=args.seed,
        data_dir=args.data_dir,
        benchmark=args.benchmark,
        authors=args.authors,
        authors_tasks=args.authors_tasks,
        authors_backends=tuple(args.authors_backends or AUTHORS_BACKENDS),
    )
    print(f"wrote {path}")
    return 0
