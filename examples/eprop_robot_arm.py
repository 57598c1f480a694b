"""One-shot robot-arm learning with natural e-prop on any backends, from Python.

The bundled meta-trained checkpoint's trainee is deployed on one core of each backend; for a few
held-out target trajectories it runs 250 ms, takes one e-prop update (only changed cells are
re-programmed), runs 250 ms more, and the kinematic and the simulated physical arm execute the
commands. Software runs first, as the reference. Backends are any registered ones, a
third-party plugin or a chip behind ``nmhw serve`` included:

    python examples/eprop_robot_arm.py [--trajectories 4] [--plot eprop_example.png]
        [--backend NAME[:KEY=VALUE,...] ...]
        e.g. --backend noisy --backend remote:url=127.0.0.1:5555,token_file=token
"""

from __future__ import annotations

import argparse

from rich.console import Console
from rich.table import Table

from l2l.eprop.evaluate import SOFTWARE, EvaluationResult, evaluate
from nmhw.cli.options import add_backend_list, backend_list

SEED = 1234


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--trajectories", type=int, default=4, help="held-out targets (default: 4)")
    parser.add_argument("--checkpoint", default=None, help="default: the bundled checkpoint")
    parser.add_argument(
        "--plot", default=None, help="save the first trajectory's end-effector paths to this PNG"
    )
    add_backend_list(parser)
    args = parser.parse_args()

    results = [
        evaluate(SOFTWARE, checkpoint=args.checkpoint, trajectories=args.trajectories, seed=SEED)
    ]
    for name, config in backend_list(args):
        results.append(
            evaluate(
                name,
                backend_config=config,
                checkpoint=args.checkpoint,
                trajectories=args.trajectories,
                seed=SEED,
            )
        )
    table = Table(
        title=f"One-shot robot arm, {args.trajectories} held-out targets (seed {SEED}): "
        "before → after the single on-chip update"
    )
    for column in (
        "backend",
        "ω RMSE base (rad/s)",
        "ω RMSE shoulder (rad/s)",
        "end effector (cm)",
        "simulated robot (cm)",
        "devices re-programmed",
    ):
        table.add_column(
            column, justify="left" if column == "backend" else "right", no_wrap=column == "backend"
        )
    for r in results:
        vel0, vel = r.rmse_velocity(before=True).mean(0), r.rmse_velocity().mean(0)
        table.add_row(
            r.extra["label"],
            f"{vel0[0]:.3f} → {vel[0]:.3f}",
            f"{vel0[1]:.3f} → {vel[1]:.3f}",
            f"{r.rmse_position_cm('kinematic', before=True).mean():.1f} → "
            f"{r.rmse_position_cm('kinematic').mean():.1f}",
            f"{r.rmse_position_cm('physical').mean():.1f}",
            f"{r.devices_reprogrammed.float().mean():,.0f}",
        )
    console = Console()
    console.width = max(console.width, 110)  # the table needs them; pipes report 80
    console.print(table)
    if args.plot:
        plot_paths(results, args.plot)
        print(f"wrote {args.plot}")


def plot_paths(results: list[EvaluationResult], path: str) -> None:
    """The first target and each run's kinematic path after the update, with the simulated
    robot's on the last backend, seen from above and from the side; the legend below the data."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6))
    last = results[-1]
    lines = [("target", results[0].tasks.position_m[0], {"color": "k", "lw": 2.5})]
    lines += [
        (f"{r.extra['label']} (arm)", r.paths_m["kinematic"][0], {"lw": 1.3}) for r in results
    ]
    lines.append(
        (
            f"{last.extra['label']} (simulated robot)",
            last.paths_m["physical"][0],
            {"ls": ":", "lw": 1.8},
        )
    )
    for ax, (j, view) in zip(
        axes, ((1, "seen from above"), (2, "seen from the side")), strict=True
    ):
        for label, xyz_m, style in lines:
            ax.plot(xyz_m[:, 0] * 100, xyz_m[:, j] * 100, label=label, **style)
        ax.set_xlabel("x (cm)")
        ax.set_ylabel(f"{'yz'[j - 1]} (cm)")
        ax.set_title(view)
        ax.set_aspect("equal", adjustable="datalim")
        ax.grid(alpha=0.3)
    fig.suptitle("End-effector paths after the one-shot update (first held-out target)")
    fig.legend(*axes[0].get_legend_handles_labels(), loc="lower center", ncol=3, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


if __name__ == "__main__":
    main()
