"""Few-shot Omniglot with MAML on any backends, from Python.

Loads the bundled meta-trained checkpoint, draws unseen 5-way 5-shot test tasks, deploys the
network on each backend through ``nmhw.deploy`` and adapts the dense head on-chip with 4
delta-rule updates, printing query accuracy after each update. Backends are any registered
ones, a third-party plugin or a chip behind ``nmhw serve`` included:

    python examples/maml_omniglot.py [--tasks 20] [--model 32bit-noise|32bit|4bit]
        [--checkpoint runs/maml-authors.pt]   # any checkpoint, e.g. of `l2l maml import`
        [--backend NAME[:KEY=VALUE,...] ...]
        e.g. --backend noisy --backend remote:url=127.0.0.1:5555,token_file=token
"""

from __future__ import annotations

import argparse
from pathlib import Path

from rich.console import Console
from rich.table import Table

from l2l.maml.evaluate import (
    BUNDLED_MODELS,
    bundled_checkpoint,
    evaluate_checkpoint,
    load_meta_trained,
)
from l2l.maml.train import model_label
from nmhw.cli.options import add_backend_list, backend_list


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--tasks", type=int, default=20, help="unseen test tasks (default: 20)")
    parser.add_argument(
        "--model",
        choices=BUNDLED_MODELS,
        default=BUNDLED_MODELS[0],
        help=f"bundled meta-trained model (default: {BUNDLED_MODELS[0]})",
    )
    parser.add_argument("--checkpoint", type=Path, help="any MAML checkpoint instead of --model")
    parser.add_argument(
        "--seed", type=int, default=0, help="seeds the tasks and the cores (default: 0)"
    )
    add_backend_list(parser)
    args = parser.parse_args()

    checkpoint = args.checkpoint or bundled_checkpoint(args.model)
    meta = load_meta_trained(checkpoint)
    table = Table(
        title=f"Query accuracy (%) after each on-chip update: model {model_label(meta.config)} "
        f"({checkpoint}, {meta.iteration} meta-iterations), {args.tasks} test tasks, "
        f"seed {args.seed}"
    )
    for column in (
        "backend",
        *(f"step {s}" for s in range(meta.config["inner_steps"] + 1)),
        "devices / update",
    ):
        table.add_column(
            column, justify="left" if column == "backend" else "right", no_wrap=column == "backend"
        )
    for name, config in backend_list(args):
        # the same test tasks on every backend (seeded); the checkpoint's inner-loop settings
        result = evaluate_checkpoint(
            checkpoint, backend=name, backend_config=config, tasks=args.tasks, seed=args.seed
        )
        table.add_row(
            result.label,
            *(f"{100 * a:.1f}" for a in result.accuracy),
            f"{result.public()['devices_per_update']:,}",
        )
    console = Console()
    console.width = max(console.width, 110)  # the table needs them; pipes report 80
    console.print(table)


if __name__ == "__main__":
    main()
