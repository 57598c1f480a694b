"""``l2l maml report``: evaluate the meta-trained checkpoints on every backend and write
``docs/results-maml.md`` with its figures (loss curves, accuracy per step, head histograms)."""

from __future__ import annotations

import json
import os
import platform
import shlex
import sys
from datetime import datetime, timezone
from pathlib import Path

import torch

from l2l.maml.authors_report import (
    AUTHORS_BACKENDS,
    authors_section,
    evaluate_authors,
    imported_from,
)
from l2l.maml.evaluate import BUNDLED_MODELS, bundled_checkpoint, evaluate_checkpoint
from l2l.maml.figures import plot_accuracy, plot_histograms, plot_training
from l2l.maml.result import EvaluationResult
from l2l.maml.train import model_label, read_maml_checkpoint
from l2l.reporting import percent_interval, quoted_benchmark, saved_numbers
from l2l.training import command_history, format_command
from nmhw.io import atomic_write_bytes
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
  measured on the programmed cores, `docs/deploy.md`); per task, program the meta-learned head, \
then 4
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
    return (
        f"{os.cpu_count()}-core CPU ({platform.machine()}), torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads"
    )


def _commands_markdown(entries: list, separator: str) -> str:
    return separator.join(format_command(c) for c in command_history(entries, 0, ""))


def replot(out: str | os.PathLike[str] = "docs/results-maml.md") -> list[Path]:
    """Redraw the figures drawn from the report's saved numbers (accuracy, head histograms)
    from ``out``'s JSON, without evaluating anything."""
    out = Path(out)
    raw = saved_numbers(out.with_suffix(".json"), list, "rerun the report without --replot")
    results = {label: rows for label, rows in raw.items() if label not in ("more_tasks", "authors")}
    figures = out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    paths = [figures / "maml_accuracy.png", figures / "maml_head_histograms.png"]
    plot_accuracy(results, paths[0])
    plot_histograms(results, paths[1])
    return paths


def _public(result: EvaluationResult) -> dict:
    """The result as JSON, naming the checkpoint by file name (no machine-specific path)."""
    return dict(result.public(), checkpoint=Path(result.checkpoint).name)


Variant = tuple[str, str, str]
"""A model as evaluated: its label, its checkpoint's path, the rounding it is programmed with."""


def _variants(states: dict[str, dict]) -> list[Variant]:
    """Every model as trained, and each 4-bit one also as deployed at its nearest levels."""
    variants = [(label, state["path"], "stochastic") for label, state in states.items()]
    variants += [
        (f"{label}, nearest rounding", state["path"], "nearest")
        for label, state in states.items()
        if state["config"]["bits"] == 4
    ]
    return variants


def _evaluate(
    variant: Variant,
    spec: tuple[str, dict],
    tasks: int,
    seed: int,
    data_dir: str | os.PathLike[str] | None,
) -> EvaluationResult:
    """One model on one backend (``spec``: its name and options)."""
    _, path, rounding = variant
    name, config = spec
    return evaluate_checkpoint(
        path,
        backend=name,
        backend_config=config,
        tasks=tasks,
        seed=seed,
        data_dir=data_dir,
        rounding=rounding,
    )


def _training_table(states: dict[str, dict]) -> list[str]:
    """One row per checkpoint: its schedule, final loss, held-out accuracy and commands."""
    lines = [
        "| model | iterations | meta-batch | seed | wall time | final train loss (last 100 it.) "
        "| held-out acc. (last) | commands |",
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
    return lines


def _accuracy_table(rows: list[tuple[str, EvaluationResult]]) -> list[str]:
    """One row per model and backend: accuracy after each update, devices per update."""
    lines = [
        "| model | backend | tasks | "
        + " | ".join(f"step {s}" for s in range(5))
        + " | devices/update |",
        "|---|---|---|" + "---|" * 6,
    ]
    for label, r in rows:
        cells = " | ".join(percent_interval(a, c) for a, c in zip(r.accuracy, r.ci95, strict=True))
        lines.append(
            f"| {label} | {r.label} | {r.tasks} | {cells} | {r.public()['devices_per_update']:,} |"
        )
    return lines


def _command() -> str:
    """The report's command line as run (as ``l2l maml report`` when called from Python)."""
    if "report" not in sys.argv:
        return "l2l maml report"
    return shlex.join(["l2l", "maml", *sys.argv[sys.argv.index("report") :]])


def _page(
    out: Path,
    states: dict[str, dict],
    rows: list[tuple[str, EvaluationResult]],
    tasks: int,
    seed: int,
    benchmark: str | os.PathLike[str] | None,
    authors: list[str],
) -> list[str]:
    """The page's lines: the checkpoints, the accuracy tables, the figures, the authors' weights
    (``authors``: that section's lines), the protocol."""
    raw_name = out.with_suffix(".json").name
    return [
        "# MAML few-shot Omniglot: results",
        "",
        (
            f"Generated by `{_command()}` on {datetime.now(timezone.utc):%Y-%m-%d %H:%M} UTC, "
            f"{_machine()}. Raw numbers: [`{raw_name}`]({raw_name}). "
            f"Test tasks: {tasks} unrotated 5-way 5-shot tasks (5 queries per class) of the "
            f"evaluation alphabets, seed {seed}; every backend sees the same tasks."
        ),
        "",
        "## Meta-training",
        "",
        *_training_table(states),
        "",
        "![meta-training loss](figures/maml_loss.png)",
        "",
        "## Accuracy after each on-chip update",
        "",
        (
            "Query accuracy (%, mean ± 95 % interval over tasks) after 0–4 delta-rule updates of "
            "the dense head on the hardware; devices = PCM devices re-programmed per update (mean)."
        ),
        "",
        *_accuracy_table(rows),
        "",
        "![accuracy per update](figures/maml_accuracy.png)",
        "",
        "## The head's weights before and after each update",
        "",
        (
            "Fractions of the 280 head weights (as read back from the cores) in five equal bins "
            "of w / max|w|, averaged over tasks."
        ),
        "",
        "![head weight histograms](figures/maml_head_histograms.png)",
        "",
        *quoted_benchmark(
            benchmark,
            "Speed of meta-training",
            "Seconds per meta-iteration, the batched path against a plain per-task loop in the "
            "same run, and the fraction of this machine's measured matmul FLOP rate each reaches, "
            "as printed by `benchmarks/bench_maml.py` (its first lines give the machine, threads "
            "and load):",
        ),
        *authors,
        PROTOCOL,
    ]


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
    authors: str | os.PathLike[str] | None = None,
    authors_tasks: int = 500,
    authors_backends: tuple[str, ...] = AUTHORS_BACKENDS,
) -> Path:
    """Evaluate every checkpoint on every backend on ``tasks`` test tasks (and, if
    ``more_tasks``, the first checkpoint and the first 4-bit one at its nearest levels on
    ``more_backends`` on that many tasks), and the authors' imported weights ``authors`` on
    ``authors_backends`` on ``authors_tasks`` tasks, then write the page; the saved output of
    ``benchmarks/bench_maml.py`` in ``benchmark`` is quoted as the speed section."""
    out = Path(out)
    source = imported_from(authors) if authors is not None else None
    figures = out.parent / "figures"
    figures.mkdir(parents=True, exist_ok=True)
    if checkpoints is None:
        checkpoints = [p for p in map(bundled_checkpoint, BUNDLED_MODELS) if p.is_file()]
    registered = available_backends()
    backends = backends or [b for b in DEFAULT_BACKENDS if b in registered]
    specs = {
        spec: BackendSpec.parse(spec)
        for spec in [*backends, *more_backends, *(authors_backends if authors else ())]
    }
    states = {}
    for path in checkpoints:
        state = read_maml_checkpoint(path)
        states[model_label(state["config"])] = state | {"path": str(path)}
    variants = _variants(states)
    results = {
        v[0]: [_evaluate(v, specs[spec], tasks, seed, data_dir) for spec in backends]
        for v in variants
    }
    larger = []
    if more_tasks:
        first_4bit = [v for v in variants if v[2] == "nearest"][:1]
        larger = [
            (v[0], _evaluate(v, specs[spec], more_tasks, seed, data_dir))
            for v in [variants[0], *first_4bit]
            for spec in more_backends
            if specs[spec][0] in registered
        ]

    authors_rows = (
        evaluate_authors(
            authors, {b: specs[b] for b in authors_backends}, authors_tasks, seed, data_dir
        )
        if authors is not None
        else []
    )

    raw = {label: [_public(r) for r in rows] for label, rows in results.items()}
    plot_training(states, figures / "maml_loss.png")
    plot_accuracy(raw, figures / "maml_accuracy.png")
    plot_histograms(raw, figures / "maml_head_histograms.png")
    raw["more_tasks"] = [dict(_public(r), model=label) for label, r in larger]
    raw["authors"] = [dict(_public(r), run=label) for label, r in authors_rows]
    atomic_write_bytes(out.with_suffix(".json"), json.dumps(raw, indent=1).encode())
    rows = [(label, r) for label, rs in results.items() for r in rs] + larger
    section = authors_section(authors, source, authors_rows, seed) if authors else []
    page = _page(out, states, rows, tasks, seed, benchmark, section)
    atomic_write_bytes(out, ("\n".join(page) + "\n").encode())
    return out
