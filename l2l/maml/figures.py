"""The figures of ``l2l maml report``: meta-training curves from the checkpoints, accuracy per
on-chip update and the head's weight histograms from the evaluations' saved numbers."""

from __future__ import annotations

import itertools
from pathlib import Path

import torch

from nmhw.registry import BackendSpec


def _smooth(values: torch.Tensor, window: int) -> torch.Tensor:
    if len(values) < window:
        return values
    kernel = torch.ones(1, 1, window) / window
    return torch.nn.functional.conv1d(values.view(1, 1, -1), kernel).flatten()


def plot_training(states: dict[str, dict], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, (ax_loss, ax_acc) = plt.subplots(1, 2, figsize=(10, 3.6))
    for label, state in states.items():
        hist = state["history"].float()
        if not len(hist):
            continue
        start = (state.get("initialized_from") or {}).get(
            "iteration", 0
        )  # fine-tuned: after its source
        window = max(1, min(100, len(hist) // 10))
        it = start + (hist[window - 1 :, 0] if len(hist) >= window else hist[:, 0])
        (line,) = ax_loss.plot(
            it, _smooth(hist[:, 1], window), label=f"{label} (train, {window}-it mean)"
        )
        ax_acc.plot(it, _smooth(hist[:, 2], window), color=line.get_color(), label=f"{label} train")
        val = state["validation"].float()
        if len(val):
            ax_acc.plot(
                start + val[:, 0],
                val[:, 2],
                "o--",
                ms=3,
                color=line.get_color(),
                label=f"{label} held-out tasks",
            )
    xlabel = "meta-iteration (a fine-tuned model's count starts at its source's)"
    ax_loss.set(xlabel=xlabel, ylabel="query loss after 4 steps", title="meta-training loss")
    ax_acc.set(xlabel=xlabel, ylabel="query accuracy", title="meta-training accuracy")
    for ax in (ax_loss, ax_acc):
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def _label(r: dict) -> str:
    """A saved result's backend label (results saved before labels were saved have none)."""
    return r.get("label") or BackendSpec(r["backend"], r.get("backend_config") or {}).label()


def plot_accuracy(results: dict[str, list[dict]], path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, len(results), figsize=(5 * len(results), 3.6), squeeze=False)
    for ax, (label, rows) in zip(axes[0], results.items(), strict=True):
        for r in rows:
            steps = range(len(r["accuracy"]))
            ax.errorbar(
                steps,
                [100 * a for a in r["accuracy"]],
                yerr=[100 * c for c in r["ci95"]],
                marker="o",
                capsize=3,
                label=_label(r),
            )
        ax.set(
            xlabel="on-chip updates",
            ylabel="query accuracy (%)",
            title=f"{label} model, {rows[0]['tasks']} test tasks",
        )
        ax.set_xticks(list(steps))
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def plot_histograms(results: dict[str, list[dict]], path: Path) -> None:
    """One panel per model (rows) and backend (columns): the head's weights, normalised by
    their largest magnitude, in five bins, one bar per number of on-chip updates."""
    import matplotlib.pyplot as plt

    models = list(results)
    backends = list(dict.fromkeys(_label(r) for rows in results.values() for r in rows))
    fig, axes = plt.subplots(
        len(models),
        len(backends),
        figsize=(2.6 * len(backends) + 1.2, 1.9 * len(models) + 1.0),
        squeeze=False,
        sharex=True,
        sharey=True,
    )
    steps = len(next(iter(results.values()))[0]["head_weight_histograms"]["fractions"])
    colours = plt.get_cmap("viridis")([s / max(steps - 1, 1) for s in range(steps)])
    for i, model in enumerate(models):
        by_backend = {_label(r): r for r in results[model]}
        for j, backend in enumerate(backends):
            ax = axes[i][j]
            r = by_backend.get(backend)
            if r is None:
                ax.set_axis_off()
                continue
            edges = r["head_weight_histograms"]["edges"]
            centres = [(a + b) / 2 for a, b in itertools.pairwise(edges)]
            width = 0.8 * (edges[1] - edges[0]) / steps  # a bin's bars fill 80 % of its width
            for s, fractions in enumerate(r["head_weight_histograms"]["fractions"]):
                ax.bar(
                    [c + (s - (steps - 1) / 2) * width for c in centres],
                    [100 * f for f in fractions],
                    width=width,
                    color=colours[s],
                    label=f"after {s} update{'s' if s != 1 else ''}",
                )
            ax.set_xticks(centres, [f"{c:.1f}" for c in centres])
            ax.grid(axis="y", alpha=0.3)
            if i == 0:
                ax.set_title(backend, fontsize=10)
            if j == 0:
                ax.set_ylabel(f"{model}\n% of weights", fontsize=8)
            if i == len(models) - 1:
                ax.set_xlabel("weight / max |weight|", fontsize=8)
            ax.tick_params(labelsize=7)
    fig.suptitle("Head weights as programmed, after 0 … 4 on-chip updates (mean over test tasks)")
    handles, labels = axes[0][0].get_legend_handles_labels()
    fig.legend(handles, labels, loc="lower center", ncol=steps, frameon=False, fontsize=8)
    fig.tight_layout(rect=(0, 0.04, 1, 0.97))
    fig.savefig(path, dpi=120)
    plt.close(fig)
