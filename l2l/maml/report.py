"""``l2l maml report``: evaluate the meta-trained checkpoints on every backend and write
``docs/results-maml.md`` with its figures (loss curves, accuracy per step, head histograms)."""

from __future__ import annotations

import itertools
import json
import os
import platform
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

import torch

from l2l.maml.evaluate import BUNDLED_MODELS, bundled_checkpoint, evaluate_checkpoint
from l2l.maml.result import EvaluationResult
from l2l.maml.train import model_label
from l2l.reporting import quoted_benchmark
from l2l.training import command_history, format_command
from nmhw.io import atomic_write_bytes, load_state
from nmhw.registry import BackendSpec, available_backends

DEFAULT_BACKENDS = ("ideal", "quantized", "pcm")

PROTOCOL = """## Protocol

- **Data**: Omniglot, 105 × 105 PNGs → bilinear 28 × 28 in [0, 1], not inverted (SPEC §3a).
  Meta-training on the 30 background alphabets (964 characters), each class of a task turned by
  one random multiple of 90°; testing on the 20 evaluation alphabets (659 characters), no
  rotation. `--split finn` switches to Finn et al.'s sizes (1,200 / 423 characters of all 1,623,
  shuffled with seed 1). Tasks: distinct classes, distinct support and query images.
- **Model**: `l2l.models.OmniglotCNN` — 4 × [3×3 conv stride 2 (+bias), ReLU, batch norm without
  affine, per-task batch statistics], 56 filters, global max pool, 56 × 5 head without bias.
- **MAML**: head-only inner loop, n = 4 SGD steps, α = 0.1, second order, Adam β = 0.001.
  The tasks of a meta-batch (in chunks of `--task-chunk`) go through the conv body in one
  channels-last call, support and query sets each normalised with their own batch statistics,
  and the head's inner loop runs in closed form as batched matmuls (tested equal to running
  each task alone, second order exact). "4 bit": every weight stochastically rounded
  to k/8, k = −8…7, in each forward pass (body once per meta-iteration, head after each inner
  update), straight-through gradient. "+ noise σ" (`--weight-noise σ`, hardware-aware
  training): in the same places every weight matrix gets Gaussian noise of σ × its output
  channel's max|w|, the scale a core maps to g_max, gradients passing straight through; the
  bundled "32-bit + noise 0.06" model is the 32-bit run continued with σ = 0.06 (its commands
  say from which iteration), about the HERMES fit's programming plus read noise at mid-range
  conductances (`docs/pcm.md`). The bundled "4-bit + noise 0.06" model is fine-tuned from that
  one (`--init-from`): each conv channel is first scaled, weights and bias together, so that
  its 95th-percentile |w| sits on the top level 0.875 — the network computes the same function,
  as batch norm removes a channel's positive scale — then trained with 4-bit rounding and
  σ = 0.06; the "4-bit" model is trained with 4-bit rounding from the start, as in the study.
- **On-chip evaluation** (`l2l maml evaluate`): deploy via `nmhw.deploy.deploy` on 2 cores
  (calibration on 100 training-split images: input ranges, then each fragment's output gain
  measured on the programmed cores, `docs/deploy.md`); per task, program the meta-learned head, then 4
  delta-rule updates Δθ = α/B (Y − F)ᵀ H from the hardware's features and softmax outputs on the
  25 support images, re-programming only the head; accuracy on the 25 queries after each.
  A 4-bit model programs its 4-bit stochastic rounding, re-drawn at every programming as in
  meta-training (host keeps the float head); the rows "4-bit, nearest rounding"
  (`l2l maml evaluate --rounding nearest`) program the nearest 4-bit levels instead.
- **Backends**: `pcm` is the backend's default device fit (HERMES, two devices per polarity);
  `pcm:preset=pcmlike` is the PCMLike fit (Joshi et al. 2020), the PCM model of the study's own
  code (SPEC §3a). Both fresh (no drift), 4-phase, 8-bit DAC/ADC; see `docs/pcm.md`.
- **Full scale (the study)**: 30,000 meta-iterations × meta-batch 40 — on a GPU:
  `l2l maml train --bits 32 --meta-batch 40 --iterations 30000 --device cuda`
  (data-parallel: `torchrun --nproc-per-node N -m l2l.cli maml train ...`). The runs above are
  scaled down to what this machine allowed (see the table); resume them with the same command.
- **Held-out accuracy** in the training table: 100 fixed unrotated tasks (seed 10,000) of the
  evaluation alphabets, in software with the model's own forward transform (4-bit rounding,
  weight noise), for monitoring only — no checkpoint is selected by it; the bundled checkpoints
  are simply the last ones written.
- **Devices per update**: only cells whose value changes are re-programmed. Every delta-rule
  update changes all 280 head weights of a 32-bit model (1,120 devices); a 4-bit model
  rewrites only the weights whose level changed.
- **Speed**: `python benchmarks/bench_maml.py` prints seconds per meta-iteration at meta-batch
  40 for the batched path (`--task-chunk`) against a per-task loop, and their fraction of the
  machine's matmul FLOP rate, measured side by side.
"""


def _machine() -> str:
    return f"{os.cpu_count()}-core CPU ({platform.machine()}), torch {torch.__version__}, {torch.get_num_threads()} threads"


def _smooth(values: torch.Tensor, window: int) -> torch.Tensor:
    if len(values) < window:
        return values
    kernel = torch.ones(1, 1, window) / window
    return torch.nn.functional.conv1d(values.view(1, 1, -1), kernel).flatten()


def _commands_markdown(entries: list, separator: str) -> str:
    return separator.join(format_command(c) for c in command_history(entries, 0, ""))


def _plot_training(states: dict[str, dict], path: Path) -> None:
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


def _plot_accuracy(results: dict[str, list[dict]], path: Path) -> None:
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


def _plot_histograms(results: dict[str, list[dict]], path: Path) -> None:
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


def replot(out: str | os.PathLike[str] = "docs/results-maml.md") -> list[Path]:
    """Redraw the figures drawn from the report's saved numbers (accuracy, head histograms)
    from ``out``'s JSON, without evaluating anything."""
    out = Path(out)
    raw = json.loads(out.with_suffix(".json").read_text())
    results = {label: rows for label, rows in raw.items() if label != "more_tasks"}
    figures = out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    paths = [figures / "maml_accuracy.png", figures / "maml_head_histograms.png"]
    _plot_accuracy(results, paths[0])
    _plot_histograms(results, paths[1])
    return paths


def _pct(a: float, c: float) -> str:
    return f"{100 * a:.1f} ± {100 * c:.1f}"


def _public(result: EvaluationResult) -> dict:
    """The result as JSON, naming the checkpoint by file name (no machine-specific path)."""
    return dict(result.public(), checkpoint=Path(result.checkpoint).name)


def write_report(
    out: str | os.PathLike[str] = "docs/results-maml.md",
    *,
    checkpoints: list[Path] | None = None,
    backends: list[str] | None = None,
    tasks: int = 100,
    more_tasks: int = 0,
    more_backends: tuple[str, ...] = ("ideal", "pcm"),
    seed: int = 0,
    data_dir: str | os.PathLike[str] | None = None,
    benchmark: str | os.PathLike[str] | None = None,
) -> Path:
    """Evaluate every checkpoint on every backend on ``tasks`` test tasks (and, if
    ``more_tasks``, the first checkpoint and the first 4-bit one at its nearest levels on
    ``more_backends`` on that many tasks), then write the page;
    the saved output of ``benchmarks/bench_maml.py`` in ``benchmark`` is quoted as the speed section."""
    out = Path(out)
    figures = out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    if checkpoints is None:
        checkpoints = [p for p in map(bundled_checkpoint, BUNDLED_MODELS) if p.is_file()]
    registered = available_backends()
    backends = backends or [b for b in DEFAULT_BACKENDS if b in registered]
    specs = {spec: BackendSpec.parse(spec) for spec in [*backends, *more_backends]}
    states = {}
    for path in checkpoints:
        state = load_state(path)
        states[model_label(state["config"])] = state | {"path": str(path)}
    variants = [(label, state["path"], "stochastic") for label, state in states.items()]
    variants += [  # a 4-bit model also as deployed at its nearest levels
        (f"{label}, nearest rounding", state["path"], "nearest")
        for label, state in states.items()
        if state["config"]["bits"] == 4
    ]
    results: dict[str, list[EvaluationResult]] = {}
    for label, path, rounding in variants:
        results[label] = [
            evaluate_checkpoint(
                path,
                backend=specs[spec][0],
                backend_config=specs[spec][1],
                tasks=tasks,
                seed=seed,
                data_dir=data_dir,
                rounding=rounding,
            )
            for spec in backends
        ]

    larger = []
    if more_tasks:
        first_4bit = [v for v in variants if v[2] == "nearest"][:1]
        for label, path, rounding in [variants[0], *first_4bit]:
            for spec in [b for b in more_backends if specs[b][0] in registered]:
                name, config = specs[spec]
                r = evaluate_checkpoint(
                    path,
                    backend=name,
                    backend_config=config,
                    tasks=more_tasks,
                    seed=seed,
                    data_dir=data_dir,
                    rounding=rounding,
                )
                larger.append((label, r))

    raw = {label: [_public(r) for r in rows] for label, rows in results.items()}
    _plot_training(states, figures / "maml_loss.png")
    _plot_accuracy(raw, figures / "maml_accuracy.png")
    _plot_histograms(raw, figures / "maml_head_histograms.png")
    raw["more_tasks"] = [dict(_public(r), model=label) for label, r in larger]
    atomic_write_bytes(out.with_suffix(".json"), json.dumps(raw, indent=1).encode())

    command = (
        shlex.join(["l2l", "maml", *sys.argv[sys.argv.index("report") :]])
        if "report" in sys.argv
        else "l2l maml report"
    )
    lines = [
        "# MAML few-shot Omniglot: results",
        "",
        (
            f"Generated by `{command}` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, "
            f"{_machine()}. Raw numbers: [`{out.with_suffix('.json').name}`]({out.with_suffix('.json').name}). "
            f"Test tasks: {tasks} unrotated 5-way 5-shot tasks (5 queries per class) of the evaluation "
            f"alphabets, seed {seed}; every backend sees the same tasks."
        ),
        "",
        "## Meta-training",
        "",
        "| model | iterations | meta-batch | seed | wall time | final train loss (last 100 it.) | held-out acc. (last) | commands |",
        "|---|---|---|---|---|---|---|---|",
    ]
    for label, state in states.items():
        cfg, hist, val = state["config"], state["history"], state["validation"]
        tail = hist[-100:, 1]
        final = (
            f"{float(tail.mean()):.3f} ± {float(tail.std() / len(tail) ** 0.5):.3f}"
            if len(tail) > 1
            else "–"
        )
        last_val = f"{100 * float(val[-1, 2]):.1f} % @ {int(val[-1, 0])}" if len(val) else "–"
        cmds = _commands_markdown(state["commands"], "<br>")
        source = state.get("initialized_from")
        if source:
            cmds = (
                f"from the {source['model']} model ({source['iteration']:,} it., "
                f"{source['elapsed_s'] / 60:.0f} min; its commands: "
                f"{_commands_markdown(source['commands'], ', ')}), then<br>{cmds}"
            )
        lines.append(
            f"| {label} | {state['iteration']:,} | {cfg['meta_batch']} | {cfg['seed']} | "
            f"{state['elapsed_s'] / 60:.0f} min | {final} | {last_val} | {cmds} |"
        )
    lines += [
        "",
        "![meta-training loss](figures/maml_loss.png)",
        "",
        "## Accuracy after each on-chip update",
        "",
        (
            "Query accuracy (%, mean ± 95 % interval over tasks) after 0–4 delta-rule updates of the "
            "dense head on the hardware; devices = PCM devices re-programmed per update (mean)."
        ),
        "",
        "| model | backend | tasks | "
        + " | ".join(f"step {s}" for s in range(5))
        + " | devices/update |",
        "|---|---|---|" + "---|" * 6,
    ]
    rows = [(label, r) for label, rs in results.items() for r in rs] + larger
    for label, r in rows:
        cells = " | ".join(_pct(a, c) for a, c in zip(r.accuracy, r.ci95, strict=True))
        lines.append(
            f"| {label} | {r.label} | {r.tasks} | {cells} | {r.public()['devices_per_update']:,} |"
        )
    lines += [
        "",
        "![accuracy per update](figures/maml_accuracy.png)",
        "",
        "## The head's weights before and after each update",
        "",
        (
            "Fractions of the 280 head weights (as read back from the cores) in five equal bins of "
            "w / max|w|, averaged over tasks."
        ),
        "",
        "![head weight histograms](figures/maml_head_histograms.png)",
        "",
        *quoted_benchmark(
            benchmark,
            "Speed of meta-training",
            "Seconds per meta-iteration, the batched path against a plain per-task loop in the same "
            "run, and the fraction of this machine's measured matmul FLOP rate each reaches, as "
            "printed by `benchmarks/bench_maml.py` (its first lines give the machine, threads and load):",
        ),
        PROTOCOL,
    ]
    atomic_write_bytes(out, ("\n".join(lines) + "\n").encode())
    return out
