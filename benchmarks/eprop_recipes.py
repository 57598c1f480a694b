"""Natural e-prop recipes side by side: short runs from one seed, their curves and held-out errors.

Each candidate is a set of TrainConfig fields (the authors' options, SPEC §4a); every run trains
from the same seed on the same target stream into ``RUNS/NAME`` (resumable: rerun the command
to continue), then the script plots the training curves and evaluates each final state on the
same held-out targets in software.

    python benchmarks/eprop_recipes.py --iterations 1500 --batch 16 --threads 1 \\
        --figure docs/figures/eprop_recipes.png

A run "diverges" here when the mean loss of its last tenth is over twice its best 100-iteration
mean (the failure of issue 16: the loss climbs and the update stops helping).
"""

from __future__ import annotations

import argparse
import os
import platform
from pathlib import Path

import torch

from l2l.eprop.config import AUTHORS_TASK
from l2l.eprop.evaluate import evaluate
from l2l.eprop.task import TaskConfig
from l2l.eprop.train import TrainConfig, train

OLD = {
    "alif_threshold_gradient": True,
    "lsg_readout_init": "normal",
    "clamp_angles_in_loss": True,
    "adam_eps": 1e-8,
}
"""The recipe of the bundled one-hot model (before issue 16)."""
CANDIDATES: dict[str, dict] = {
    "one-hot, threshold gradient (old)": {**OLD, "task": TaskConfig(steps=250, encoding="onehot")},
    "binary, threshold gradient": {**OLD, "task": TaskConfig(steps=250, encoding="binary")},
    "binary, stop-gradient": {
        **OLD,
        "alif_threshold_gradient": False,
        "task": TaskConfig(steps=250, encoding="binary"),
    },
    "binary, stop-gradient, Adam ε 1e-7": {
        **OLD,
        "alif_threshold_gradient": False,
        "adam_eps": 1e-7,
        "task": TaskConfig(steps=250, encoding="binary"),
    },
    "the authors' recipe": {"task": AUTHORS_TASK},
    "the authors' recipe, lr 5e-4": {"task": AUTHORS_TASK, "lr": 5e-4},
    "the authors' recipe, angles clamped in the loss": {
        "task": AUTHORS_TASK,
        "clamp_angles_in_loss": True,
    },
    "the authors' recipe, normal LSG readout": {"task": AUTHORS_TASK, "lsg_readout_init": "normal"},
}


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "-" for c in name).strip("-").replace("--", "-")


def _windows(values: list[float], size: int) -> list[float]:
    return [
        sum(values[i : i + size]) / len(values[i : i + size]) for i in range(0, len(values), size)
    ]


def main() -> None:
    parser = argparse.ArgumentParser(
        description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--iterations", type=int, default=1500)
    parser.add_argument("--batch", type=int, default=16)
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument("--threads", type=int, default=1)
    parser.add_argument(
        "--runs", default="runs/recipes", help="one resumable run directory per candidate"
    )
    parser.add_argument(
        "--held-out", type=int, default=32, help="held-out targets per candidate (seed 1234)"
    )
    parser.add_argument("--figure", default=None, help="write the curves here (PNG)")
    parser.add_argument(
        "--only",
        nargs="+",
        choices=list(CANDIDATES),
        metavar="NAME",
        help=f"run only these candidates, in this order (default: all of {list(CANDIDATES)})",
    )
    args = parser.parse_args()
    torch.set_num_threads(args.threads)
    print(
        f"{platform.machine()}, {os.cpu_count()} CPUs, torch {torch.__version__}, "
        f"{args.threads} thread(s); "
        f"{args.iterations} iterations at batch {args.batch}, seed {args.seed}"
    )
    histories, rows = {}, []
    for name in args.only or CANDIDATES:
        fields = CANDIDATES[name]
        config = TrainConfig(
            iterations=args.iterations,
            batch=args.batch,
            seed=args.seed,
            checkpoint_every_s=120.0,
            **fields,
        )
        run = Path(args.runs) / _slug(name)
        state = train(config, run, command=f"benchmarks/eprop_recipes.py ({name})")
        if state["iteration"] < args.iterations:
            print(f"{name}: stopped at {state['iteration']}; rerun to continue")
            return
        history = state["history"]
        histories[name] = history
        loss = _windows(history["loss"], 10)  # 100-iteration means (history points are 10 each)
        diverged = sum(loss[-max(len(loss) // 10, 1) :]) / max(len(loss) // 10, 1) > 2 * min(loss)
        held = evaluate(
            "software", checkpoint=run / "checkpoint.pt", trajectories=args.held_out, seed=1234
        )
        s = held.summary()
        rows.append(
            (
                name,
                state["wall_time_s"] / state["iteration"],
                min(loss),
                loss[-1],
                max(history["rate_lsg_hz"][-10:]),
                s["rmse_velocity"],
                s["rmse_position_cm"],
                s["before_update"]["rmse_velocity"],
                diverged,
            )
        )
    print(
        "\n| recipe | s/it | best loss (100 it) | last loss | LSG Hz (last 100) "
        "| held-out ω RMSE after / before [rad/s] | cm | diverged |"
    )
    print("|---|---|---|---|---|---|---|---|")
    for name, spi, best, last, rate, vel, cm, vel0, div in rows:
        print(
            f"| {name} | {spi:.2f} | {best:.3f} | {last:.3f} | {rate:.1f} "
            f"| {vel[0]:.3f} / {vel[1]:.3f}"
            f" (before {vel0[0]:.2f} / {vel0[1]:.2f}) | {cm:.2f} | {'yes' if div else 'no'} |"
        )
    if args.figure:
        _plot(histories, Path(args.figure), args)


def _plot(histories: dict[str, dict], path: Path, args: argparse.Namespace) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 5))
    for name, h in histories.items():
        it = _windows(h["iteration"], 5)
        axes[0].plot(it, _windows(h["loss"], 5), label=name)
        axes[1].plot(it, _windows(h["rmse_shoulder"], 5), label=name)
        axes[2].plot(it, _windows(h["rate_lsg_hz"], 5), label=name)
    for ax, title, unit in zip(
        axes,
        ("meta-loss", "ω RMSE after the update, shoulder", "LSG firing rate"),
        ("loss", "rad/s", "Hz"),
        strict=True,
    ):
        ax.set_title(title)
        ax.set_xlabel("outer iteration")
        ax.set_ylabel(unit)
        ax.grid(alpha=0.3)
    axes[0].set_yscale("log")
    handles, labels = axes[0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=4, fontsize=8, frameon=False)
    fig.suptitle(f"Recipes side by side: batch {args.batch}, seed {args.seed}, 50-iteration means")
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)
    plt.close(fig)
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
