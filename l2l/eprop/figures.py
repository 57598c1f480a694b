"""The figures of ``l2l eprop report``: the first held-out trajectory in software and on the
hardware before and after the one-shot update, the trainee's weights on the core, and the
meta-training curves."""

from __future__ import annotations

from pathlib import Path

import torch

from l2l.eprop.evaluate import SOFTWARE, EvaluationResult


def _hardware(results: dict[str, EvaluationResult]) -> str:
    """The backend the figures show against software: pcm where it ran, else the first."""
    return "pcm" if "pcm" in results else next((b for b in results if b != SOFTWARE), SOFTWARE)


def _velocities(soft: EvaluationResult, hw: EvaluationResult, hw_name: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    steps = torch.arange(soft.tasks.omega.shape[1])
    fig, axes = plt.subplots(2, 2, figsize=(10, 6), sharex=True)
    for j, joint in enumerate(("base", "shoulder")):
        for col, (label, omega) in enumerate(
            (("before the update", soft.omega_before), ("after the update", soft.omega_after))
        ):
            ax = axes[j, col]
            ax.plot(steps, soft.tasks.omega[0, :, j], "k", lw=2, label="target")
            ax.plot(steps, omega[0, :, j], label="software")
            hw_omega = hw.omega_before if col == 0 else hw.omega_after
            ax.plot(steps, hw_omega[0, :, j], "--", label=hw_name)
            ax.set_title(f"{joint}, {label}")
            ax.set_ylabel("ω [rad/s]")
    for ax in axes[1]:
        ax.set_xlabel("step [ms]")
    axes[0, 0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _trajectories(soft: EvaluationResult, hw: EvaluationResult, hw_name: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig = plt.figure(figsize=(11, 5))
    for k, (label, paths) in enumerate(
        (("before the update", "paths_before_m"), ("after the update", "paths_m"))
    ):
        ax = fig.add_subplot(1, 2, k + 1, projection="3d")
        target = soft.tasks.position_m[0] * 100
        ax.plot(*target.T, "k", lw=2, label="target")
        ax.plot(*(getattr(soft, paths)["kinematic"][0] * 100).T, label="software")
        ax.plot(*(getattr(hw, paths)["kinematic"][0] * 100).T, "--", label=hw_name)
        ax.plot(
            *(getattr(hw, paths)["physical"][0] * 100).T, ":", label=f"simulated robot ({hw_name})"
        )
        ax.set_title(label)
        ax.set_xlabel("x [cm]")
        ax.set_ylabel("y [cm]")
        ax.set_zlabel("z [cm]")
    fig.axes[0].legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _weights(hw: EvaluationResult, hw_name: str, path: Path) -> None:
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    scale = hw.weights_before.abs().max()
    bins = torch.linspace(-1, 1, 6)
    for label, w in (("before", hw.weights_before), ("after", hw.weights_after)):
        values = (w / scale).flatten().clamp(-1, 1)
        hist = torch.histc(values, bins=5, min=-1, max=1) / values.numel()
        centres = (bins[:-1] + bins[1:]) / 2
        axes[0].bar(
            (centres + (-0.08 if label == "before" else 0.08)).tolist(),
            hist.tolist(),
            width=0.16,
            label=label,
        )
        sorted_v = values.sort().values
        axes[1].plot(sorted_v.tolist(), torch.linspace(0, 1, len(sorted_v)).tolist(), label=label)
    change = (hw.weights_after - hw.weights_before).flatten()
    axes[2].hist((change[change != 0] / scale).numpy(), bins=60)
    axes[2].set_yscale("log")
    axes[2].set_xlabel("change of the re-programmed weights (normalised)")
    axes[0].set_xlabel("normalised weight (5 bins)")
    axes[0].set_ylabel("fraction")
    axes[1].set_xlabel("normalised weight")
    axes[1].set_ylabel("cumulative fraction")
    for ax in axes[:2]:
        ax.legend()
    fig.suptitle(
        f"trainee θ (input + recurrent) on {hw_name}, before and after the one-shot update"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def _training(history: dict[str, list[float]], path: Path) -> None:
    import matplotlib.pyplot as plt
    from matplotlib.ticker import EngFormatter, LogLocator, NullFormatter, StrMethodFormatter

    fig, axes = plt.subplots(1, 3, figsize=(14, 3.6))
    axes[0].plot(history["iteration"], history["loss"], label="training batches")
    axes[0].set_yscale("log")
    axes[0].set_ylabel("meta-loss")
    axes[1].plot(history["iteration"], history["rmse_base"], "C0", label="base, training batches")
    axes[1].plot(
        history["iteration"], history["rmse_shoulder"], "C1", label="shoulder, training batches"
    )
    axes[1].set_ylabel("ω RMSE after update [rad/s]")
    axes[2].plot(history["iteration"], history["rmse_cm"], "C0", label="training batches")
    axes[2].set_ylabel("end effector RMSE after update [cm]")
    if history.get("val_iteration"):  # validation on fixed targets (runs from before: none)
        val = history["val_iteration"]
        axes[1].plot(val, history["val_rmse_base"], "C0.--", label="base, validation")
        axes[1].plot(val, history["val_rmse_shoulder"], "C1.--", label="shoulder, validation")
        axes[2].plot(val, history["val_rmse_cm"], "C0.--", label="validation targets")
        losses = history.get("val_loss", [])  # recorded from a later start than the RMSEs
        axes[0].plot(val[len(val) - len(losses) :], losses, "C0.--", label="validation targets")
    if history.get("val_average_iteration"):  # the running average of the weights, validated
        val = history["val_average_iteration"]
        axes[1].plot(val, history["val_average_rmse_base"], "C2:", label="base, average weights")
        axes[1].plot(
            val, history["val_average_rmse_shoulder"], "C3:", label="shoulder, average weights"
        )
        axes[2].plot(val, history["val_average_rmse_cm"], "C2:", label="validation, average")
        axes[0].plot(val, history["val_average_loss"], "C2:", label="validation, average")
    axes[0].legend()
    for ax in axes[1:]:
        ax.set_yscale("log")
        ax.yaxis.set_major_locator(LogLocator(subs=(1.0, 2.0, 5.0)))
        ax.yaxis.set_major_formatter(StrMethodFormatter("{x:g}"))
        ax.yaxis.set_minor_formatter(NullFormatter())
        ax.legend()
    for ax in axes:
        ax.set_xlabel("outer iteration")
        ax.xaxis.set_major_formatter(EngFormatter(sep=""))  # 10k, not 10000 run into 12000
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write_figures(
    results: dict[str, EvaluationResult], history: dict[str, list[float]], out: Path
) -> list[str]:
    """Draw every figure into ``out``; their file names (the training curves only if
    ``history`` has any)."""
    import matplotlib

    matplotlib.use("Agg")

    out.mkdir(parents=True, exist_ok=True)
    soft = results[SOFTWARE]
    hw_name = _hardware(results)
    hw = results[hw_name]
    _velocities(soft, hw, hw_name, out / "eprop_velocities.png")
    _trajectories(soft, hw, hw_name, out / "eprop_trajectories.png")
    _weights(hw, hw_name, out / "eprop_weights.png")
    names = ["eprop_velocities.png", "eprop_trajectories.png", "eprop_weights.png"]
    if history.get("iteration"):
        _training(history, out / "eprop_training.png")
        names.append("eprop_training.png")
    return names
