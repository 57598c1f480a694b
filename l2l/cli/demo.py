"""``l2l demo``: the bundled meta-trained models adapting on a backend, next to software.

Few-shot Omniglot (MAML: 4 on-chip delta-rule updates of the dense head) and one-shot robot-arm
control (natural e-prop: one on-chip update of the trainee), each evaluated on the software
reference (``ideal`` cores; plain software for e-prop) and on the chosen backend, with the
study's figures alongside.
"""

from __future__ import annotations

import argparse
from typing import Any

from rich.console import Console
from rich.table import Table

from l2l.demo import run_demo
from l2l.eprop.task import MAX_TRAJECTORIES
from l2l.omniglot.data import DATA_DIR_HELP
from l2l.omniglot.tasks import MAX_TASKS
from nmhw.cli.app import json_text
from nmhw.cli.arguments import INPUT_FILE
from nmhw.cli.numbers import SEED, count

STUDY_MAML_HW_STEP4 = "≈ software (98.0 % in the authors' code, 500 tasks)"
STUDY_EPROP = {
    "software": "0.038 / 0.036 rad/s, 2.21 cm",
    "hardware": "0.127 / 0.067 rad/s, 6.69 cm",
}


def register(sub: argparse._SubParsersAction) -> None:
    p = sub.add_parser(
        "demo",
        help="bundled models adapting on a backend (the README's main job)",
        description=__doc__,
    )
    p.add_argument(
        "--backend",
        default="pcm",
        help="backend to adapt on, NAME or NAME:KEY=VALUE,... (default: pcm)",
    )
    p.add_argument(
        "--tasks", type=count(MAX_TASKS), default=100, help="Omniglot 5-way 5-shot test tasks"
    )
    p.add_argument(
        "--trajectories", type=count(MAX_TRAJECTORIES), default=4, help="held-out robot-arm targets"
    )
    p.add_argument("--seed", type=SEED, default=0)
    p.add_argument("--data-dir", help=DATA_DIR_HELP)
    p.add_argument(
        "--maml-checkpoint",
        type=INPUT_FILE,
        help="a MAML checkpoint (`l2l maml train` or `import`), not the bundled one",
    )
    p.add_argument(
        "--eprop-checkpoint",
        type=INPUT_FILE,
        help="an e-prop checkpoint or bundle (`l2l eprop train` or `import`), not the bundled one",
    )
    p.add_argument("--json", action="store_true", help="print the results as JSON")
    p.set_defaults(func=run)


def run(args: argparse.Namespace) -> int:
    console = Console(stderr=args.json)
    console.width = max(console.width, 110)  # the tables need 110 columns; pipes report 80

    def announce(learner: str, spec: str) -> None:
        if learner == "maml":
            console.print(
                f"[bold]MAML[/] few-shot Omniglot on [cyan]{spec}[/] ({args.tasks} tasks) …"
            )
        else:
            console.print(
                f"[bold]e-prop[/] one-shot robot arm on [cyan]{spec}[/] "
                f"({args.trajectories} targets) …"
            )

    results = run_demo(
        args.backend,
        tasks=args.tasks,
        trajectories=args.trajectories,
        seed=args.seed,
        data_dir=args.data_dir,
        maml_checkpoint=args.maml_checkpoint,
        eprop_checkpoint=args.eprop_checkpoint,
        on_run=announce,
    )
    if args.json:
        print(json_text(results))
        return 0
    console.print(maml_table(results["maml"]))
    console.print(eprop_table(results["eprop"]))
    console.print(f"wall time {results['wall_s']} s; seed {args.seed}")
    return 0


def maml_table(rows: dict[str, dict[str, Any]]) -> Table:
    table = Table(
        title="Few-shot Omniglot, 5-way 5-shot: query accuracy (%) after each on-chip update"
    )
    table.add_column("backend", no_wrap=True)
    for step in range(5):
        table.add_column(f"step {step}", justify="right")
    table.add_column("devices", justify="right")
    for r in rows.values():
        cells = [
            f"{100 * a:.1f}±{100 * c:.1f}" for a, c in zip(r["accuracy"], r["ci95"], strict=True)
        ]
        table.add_row(r["label"], *cells, f"{r['devices_per_update']:,}")
    first = next(iter(rows.values()))
    table.caption = (
        f"{first['tasks']} unseen tasks, {first['model']} model; "
        f"study: hardware after step 4 {STUDY_MAML_HW_STEP4}"
    )
    return table


def eprop_table(rows: dict[str, dict[str, Any]]) -> Table:
    table = Table(title="One-shot robot arm: RMSE after the single on-chip update (ω in rad/s)")
    for column in ("run", "ω base", "ω shoulder", "arm (cm)", "robot (cm)", "ω before", "devices"):
        table.add_column(column, justify="right", no_wrap=column == "run")
    for s in rows.values():
        by_arm = s["rmse_position_cm_by_arm"]
        physical = next((v["mean"] for a, v in by_arm.items() if a != "kinematic"), float("nan"))
        before = s["before_update"]["rmse_velocity"]
        table.add_row(
            s["label"],
            f"{s['rmse_velocity'][0]:.3f}±{s['rmse_velocity_std'][0]:.3f}",
            f"{s['rmse_velocity'][1]:.3f}±{s['rmse_velocity_std'][1]:.3f}",
            f"{s['rmse_position_cm']:.2f}±{s['rmse_position_cm_std']:.2f}",
            f"{physical:.2f}",
            f"{before[0]:.2f} / {before[1]:.2f}",
            f"{s['devices_reprogrammed']:,.0f}",
        )
    table.caption = (
        f"{next(iter(rows.values()))['trajectories']} held-out targets; arm = kinematic, "
        f"robot = simulated physical arm; study: software {STUDY_EPROP['software']}, "
        f"hardware {STUDY_EPROP['hardware']}"
    )
    return table
