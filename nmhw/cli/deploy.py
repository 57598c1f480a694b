"""``nmhw deploy``: load a model, map it onto cores, calibrate, program, verify, save.

    nmhw deploy model.pt2 --backend pcm [--cores N] [--verify] [--save chip.pt] [--json]
    nmhw deploy weights.pt --model package.module:factory --input-shape 1,28,28 --backend ideal

Shows a progress bar per phase on stderr and prints the mapping report (per layer its matrix,
fragments, core and region; per core its utilisation; totals); ``--json`` prints the same as
one JSON object on stdout.
"""

from __future__ import annotations

import argparse
import json
import math

import torch
from rich.console import Console

from nmhw.cli.arguments import INPUT_FILE, output_file
from nmhw.cli.display import ProgressBars, print_report
from nmhw.cli.numbers import MAX_CORES, SEED, count
from nmhw.cli.options import add_backend_options, backend_config, deploy_flag_hints
from nmhw.constants import DEFAULT_CORES
from nmhw.deploy import deploy, load_model
from nmhw.deploy.calibration import DEFAULT_BATCH, default_batch
from nmhw.deploy.loading import LoadedModel, exported_batch
from nmhw.deploy.report import mapping_report
from nmhw.errors import ConfigError
from nmhw.io import load_state
from nmhw.registry import BackendSpec

MAX_BATCH_VALUES = 2**28
"""The most values a drawn calibration batch may hold (1 GiB of float32, drawn twice)."""


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "deploy",
        help="map, calibrate and program a model onto cores",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    p.add_argument(
        "model_file",
        nargs="?",
        metavar="MODEL",
        help="torch.export archive, state_dict file (with --model) or pickled module "
        "(with --trust-pickle)",
    )
    p.add_argument(
        "--backend",
        required=True,
        help="registered backend (see `nmhw backends`): NAME or NAME:KEY=VALUE,...",
    )
    add_backend_options(p)
    p.add_argument(
        "--cores",
        type=count(MAX_CORES),
        default=DEFAULT_CORES,
        help=f"number of cores (default {DEFAULT_CORES})",
    )
    p.add_argument(
        "--model",
        dest="factory",
        metavar="PKG.MOD:FACTORY",
        help="factory that builds the architecture (for a state_dict, or alone for a fresh model)",
    )
    p.add_argument(
        "--trust-pickle",
        action="store_true",
        help="allow loading pickled files (this runs code from the file: only for files you trust)",
    )
    p.add_argument(
        "--input-shape",
        metavar="C,H,W",
        help="shape of one input sample, for the default calibration batch",
    )
    p.add_argument(
        "--calibration",
        type=INPUT_FILE,
        metavar="FILE",
        help="a tensor of model inputs saved with torch.save",
    )
    p.add_argument(
        "--batch",
        type=count(MAX_BATCH_VALUES),
        default=DEFAULT_BATCH,
        help="uniform [0, 1) inputs drawn for calibration, and again for --verify, of "
        "--input-shape or an export archive's input shape (an archive exported at a static batch "
        f"size N runs them N at a time, their number rounded up to a multiple of N; default "
        f"{DEFAULT_BATCH}); unused with --calibration FILE, which serves both",
    )
    p.add_argument(
        "--no-output-calibration",
        action="store_true",
        help="keep the backends' own output (ADC) ranges instead of measuring each fragment's "
        "output gain on the calibration batch",
    )
    p.add_argument(
        "--seed",
        type=SEED,
        default=0,
        help="seeds the cores, the default batches and a factory-built model",
    )
    p.add_argument(
        "--verify", action="store_true", help="compare hardware and software outputs on a batch"
    )
    p.add_argument(
        "--save",
        type=output_file("the chip", "chip.pt"),
        metavar="FILE",
        help="write the programmed chip state here (atomically)",
    )
    p.add_argument("--json", action="store_true", help="print the report as JSON")
    p.set_defaults(func=run)


def _batches(args: argparse.Namespace, loaded: LoadedModel) -> tuple[torch.Tensor, torch.Tensor]:
    """Calibration and verification batches: the user's data, else uniform [0, 1) samples."""
    if args.calibration:
        data = load_state(args.calibration)
        if not isinstance(data, torch.Tensor) or data.dim() < 1 or not data.is_floating_point():
            raise ConfigError(
                f"--calibration {args.calibration}: "
                "expected a floating-point tensor of model inputs"
            )
        if data.shape[0] == 0:
            raise ConfigError(
                f"--calibration {args.calibration}: holds no inputs (shape "
                f"{tuple(data.shape)}); save at least one sample along the first dimension"
            )
        if not bool(torch.isfinite(data).all()):
            raise ConfigError(
                f"--calibration {args.calibration}: the inputs contain NaN or infinite values"
            )
        return data.float(), data.float()
    example, batch = loaded.example_input, args.batch
    if args.input_shape:
        try:
            shape = tuple(int(v) for v in args.input_shape.split(","))
        except ValueError:
            raise ConfigError(
                f"--input-shape {args.input_shape!r}: "
                "write integers separated by commas, e.g. 1,28,28"
            ) from None
    elif example is not None:  # an archive exported at a static batch size runs whole pieces
        shape, static = tuple(example.shape[1:]), exported_batch(loaded.model)
        if static is not None and batch > 0:
            batch = -(-batch // static) * static
    else:
        modules = loaded.model.modules() if isinstance(loaded.model, torch.nn.Module) else ()
        first = next(
            (
                m
                for m in modules
                if isinstance(m, (torch.nn.Linear, torch.nn.Conv1d, torch.nn.Conv2d))
            ),
            None,
        )
        if not isinstance(first, torch.nn.Linear):
            raise ConfigError(
                "cannot tell the model's input shape: "
                "pass --input-shape (e.g. 1,28,28) or --calibration FILE"
            )
        shape = (first.in_features,)
    if batch < 1 or any(v < 1 for v in shape):
        raise ConfigError("--batch and --input-shape must be positive")
    if math.prod((batch, *shape)) > MAX_BATCH_VALUES:
        raise ConfigError(
            f"--batch {batch} of --input-shape {','.join(map(str, shape))} is "
            f"{math.prod((batch, *shape)):,} values, over {MAX_BATCH_VALUES:,} (1 GiB of float32); "
            "draw fewer inputs or pass --calibration FILE"
        )
    return default_batch(shape, batch, args.seed), default_batch(shape, batch, args.seed + 1)


def run(args: argparse.Namespace) -> int:
    torch.manual_seed(args.seed)  # a factory-built model's initialisation is reproducible too
    with deploy_flag_hints():
        loaded = load_model(args.model_file, factory=args.factory, trust_pickle=args.trust_pickle)
        calibration, check = _batches(args, loaded)
        backend, options = BackendSpec.parse(args.backend)
        with ProgressBars() as progress:
            chip = deploy(
                loaded.model,
                backend=backend,
                cores=args.cores,
                seed=args.seed,
                calibration=calibration,
                calibrate_outputs=not args.no_output_calibration,
                backend_config=backend_config(args, options),
                on_progress=progress,
                source=loaded.source,
            )
    try:
        reference = (
            loaded.model.module()
            if isinstance(loaded.model, torch.export.ExportedProgram)
            else loaded.model
        )
        verified = chip.verify(reference, check) if args.verify else None
        report = mapping_report(chip, verified)
        if args.save:
            chip.save(args.save)
            report["saved"] = str(args.save)
    finally:
        chip.close()
    if args.json:
        print(json.dumps(report, indent=2))
    else:
        print_report(report, Console())
        if args.save:
            Console().print(f"saved the programmed chip to {args.save}")
    return 0
