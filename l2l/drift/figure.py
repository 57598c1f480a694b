"""The figure of ``l2l drift report``: learning against the chip's age, MAML's accuracy and
e-prop's errors, with and without the drift correction, next to the ablations."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path

from l2l.drift.runs import ABLATIONS
from l2l.eprop.tables import STUDY

FIGURE = "drift_learning_vs_age.png"


def draw_figure(
    rows: Callable[..., list[tuple[str, dict]]],
    ages: list[str],
    out: Path,
    maml_labels: dict[Path, str],
    eprop: Path,
) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(2, 2, figsize=(13, 8.5))
    x = list(range(len(ages)))
    first = next(iter(maml_labels))

    def plot(ax, learner, path, ablation, value, color, label):
        """One series per correction; lines join only neighbouring ages (no line across an age
        that was not run)."""
        for corrected, style in ((True, "-"), (False, "--")):
            found = dict(rows(learner, path, corrected, ablation))
            if not found:
                continue
            xs, ys = [x[ages.index(a)] for a in found], [value(r) for r in found.values()]
            tag = "corrected" if corrected else "not corrected"
            marker = "o" if corrected else "s"
            ax.plot(xs, ys, marker, color=color, ms=4, label=f"{label}, {tag}")
            for i in range(len(xs) - 1):
                if xs[i + 1] == xs[i] + 1:
                    ax.plot(xs[i : i + 2], ys[i : i + 2], style, color=color)

    def accuracy(r):
        return 100 * r["accuracy"][-1]

    for k, (path, label) in enumerate(maml_labels.items()):
        plot(axes[0, 0], "maml", path, "none", accuracy, f"C{k}", label)
    axes[0, 0].set_title("MAML, 5-way 5-shot Omniglot")
    plot(axes[0, 1], "maml", first, "none", accuracy, "C0", maml_labels[first])
    for k, name in enumerate(n for n, a in ABLATIONS.items() if a.learner == "maml"):
        plot(axes[0, 1], "maml", first, name, accuracy, f"C{k + 2}", ABLATIONS[name].label)
    axes[0, 1].set_title(f"MAML, {maml_labels[first]}: what holds it up (ablations)")
    for ax in axes[0]:
        ax.set_ylabel("query accuracy after 4 updates [%]")
    study = STUDY["PCM hardware"]
    for j, joint in enumerate(("base", "shoulder")):
        plot(
            axes[1, 0], "eprop", eprop, "none", lambda r, j=j: r["rmse_velocity"][j], f"C{j}", joint
        )
        axes[1, 0].axhline(study[j][0], color=f"C{j}", lw=0.8, alpha=0.6)
    plot(
        axes[1, 0],
        "eprop",
        eprop,
        "software-first-run",
        lambda r: r["rmse_velocity"][0],
        "C2",
        "base, " + ABLATIONS["software-first-run"].label,
    )
    axes[1, 0].set_ylabel("ω RMSE after the update [rad/s]")
    axes[1, 0].set_title("e-prop, one-shot robot arm (thin lines: study, fresh PCM)")
    plot(axes[1, 1], "eprop", eprop, "none", lambda r: r["rmse_position_cm"], "C0", "chip")
    plot(
        axes[1, 1],
        "eprop",
        eprop,
        "software-first-run",
        lambda r: r["rmse_position_cm"],
        "C2",
        ABLATIONS["software-first-run"].label,
    )
    axes[1, 1].axhline(study[2][0], color="k", lw=0.8, alpha=0.6)
    axes[1, 1].set_ylabel("end-effector RMSE after the update [cm]")
    axes[1, 1].set_title("e-prop, end effector (thin line: study, fresh PCM)")
    for ax in axes.flat:
        ax.set_xticks(x, ages)
        ax.set_xlabel("chip age after programming")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(out, dpi=110)
    plt.close(fig)
