"""``l2l eprop report``: docs/results-eprop.md and its figures, from a checkpoint and the backends.

Every number in the page is computed here by :func:`l2l.eprop.evaluate.evaluate`, on held-out
targets drawn with the given seed; the page records the command that produced it.
"""

from __future__ import annotations

import os
import platform
import shlex
import sys
from pathlib import Path

import torch

from l2l.eprop.checkpoint import BUNDLED, commands_of, read_checkpoint
from l2l.eprop.evaluate import GATE_TRAJECTORIES, SOFTWARE, EvaluationResult, evaluate
from l2l.eprop.figures import write_figures
from l2l.eprop.tables import GOAL, goal_lines, results_table
from l2l.reporting import quoted_benchmark
from l2l.training import command_history, format_command
from nmhw import available_backends

DEFAULT_BACKENDS = ("ideal", "quantized", "pcm")


def _chosen_by_validation(state: dict) -> str:
    """How the bundle was chosen, when it is a run's best-validated weights or their average."""
    best, average = state.get("best_validation"), state.get("weights") == "average"
    weights = "running average of the weights" if average else "weights"
    if not best or best["iteration"] != state["iteration"]:
        return f"; the run's {weights} (`l2l eprop bundle --average`)" if average else ""
    targets = state["config"]["val_trajectories"]  # recorded with best_validation
    return (
        f"; the run's {weights} of lowest validation loss so far ({best['loss']:.5f} on "
        f"{targets} validation targets, `l2l eprop bundle --best`)"
    )


def _speed(benchmark: str | os.PathLike[str] | None) -> list[str]:
    return quoted_benchmark(
        benchmark,
        "Speed of meta-training",
        "Seconds per outer iteration (LSG + two trainee runs + update + loss + backward), the fast "
        "implementation against the straightforward time loop (`l2l/eprop/reference.py`) in the "
        "same run, and (`kept-mem`) with malloc keeping freed memory, as the `l2l` command line "
        "runs it (`nmhw/memory.py`), as printed by `benchmarks/bench_eprop.py` (its first lines "
        "give threads, repeats and machine load):",
    )


AUTHORS_IN_THEIR_CODE = (
    "0.051 / 0.044 rad/s and 2.37 cm on the 461 of 900 targets that stay within "
    "the joint limits (software; shared/authors-checkpoints/README.md)"
)


def _evaluate_all(
    checkpoint: str | os.PathLike[str],
    backends: list[str],
    trajectories: int,
    seed: int,
    device: str,
) -> dict[str, EvaluationResult]:
    return {
        b: evaluate(b, checkpoint=checkpoint, trajectories=trajectories, seed=seed, device=device)
        for b in [SOFTWARE, *backends]
    }


def _authors_section(
    authors: str | os.PathLike[str] | None,
    backends: list[str],
    trajectories: int,
    seed: int,
    device: str,
    authors_code: str | os.PathLike[str] | None,
) -> list[str]:
    """The authors' released weights (a bundle of ``l2l eprop import``) on held-out targets, and
    the saved output of ``benchmarks/eprop_authors_code.py`` (their code and ours, same targets)."""
    if authors is None:
        return []
    results = _evaluate_all(authors, backends, trajectories, seed, device)
    return [
        "## The authors' released weights, in our code",
        "",
        (
            f"`{authors}`, written by `l2l eprop import "
            f"../shared/authors-checkpoints/robot-eprop.pickle --out {authors}` (their binary "
            f"code, 249 steps), on {trajectories} held-out targets (seed {seed}). Their own code "
            f"gives {AUTHORS_IN_THEIR_CODE}"
            + (
                "; their code run here on another 900 targets of their generator: the next section."
                if authors_code
                else "."
            )
        ),
        "",
        *results_table(results),
        "",
        *quoted_benchmark(
            authors_code,
            "Their code and ours on the same targets",
            "Their TensorFlow code runs their model on their target generator; ours runs on "
            "exactly those inputs (the targets and their position code), as printed by "
            "`benchmarks/eprop_authors_code.py compare` (its docstring gives the three steps):",
        ),
    ]


def _study_section(
    study: str | os.PathLike[str] | None,
    backends: list[str],
    trajectories: int,
    seed: int,
    device: str,
) -> list[str]:
    """The study-schedule run's checkpoint on the same targets: how far it is, and how good."""
    if study is None:
        return []
    state = read_checkpoint(study)
    config = state["config"]
    done = state["iteration"]
    base, shoulder, cm = GOAL[SOFTWARE]
    return [
        "## The study-schedule run, in progress",
        "",
        (
            f"`{study}`: **{done:,} of the study's 100,000 iterations** ({done / 100_000:.1%}) at "
            f"batch {config['batch']}, {state['wall_time_s'] / 3600:.1f} h of training wall time, "
            f"{config['task']['encoding']} code; trained by {_trained_by(state)}. On the same "
            f"{trajectories} held-out targets as the bundle above: its latest weights, which "
            "swing between validations (the training figure). The weights or running average "
            "of lowest validation loss so far (`best.pt`, other targets) become the bundle "
            "(`l2l eprop bundle --best`) when, in software, they meet the goal (ω base ≤ "
            f"{base} and shoulder ≤ {shoulder} rad/s, end effector ≤ {cm} cm) and beat it on "
            "both joints' ω, on "
            f"{GATE_TRAJECTORIES} held-out targets (`l2l eprop evaluate --trajectories "
            f"{GATE_TRAJECTORIES} --seed 1234`, this report's defaults) and on 1,024 others "
            "(`--trajectories 1024 --seed 30000`), and then meet the goal once more on a fresh "
            "1,024 (`--seed 40000`)."
        ),
        "",
        *results_table(_evaluate_all(study, backends, trajectories, seed, device)),
        "",
    ]


def _recipes_section(recipes: str | os.PathLike[str] | None) -> list[str]:
    section = quoted_benchmark(
        recipes,
        "Recipes side by side",
        "Short runs from one seed on one target stream, each recipe a set of `TrainConfig` fields, "
        "as printed by `benchmarks/eprop_recipes.py` (its first line gives the run's size):",
    )
    return section + (["![eprop_recipes.png](figures/eprop_recipes.png)", ""] if section else [])


def _command(source: Path, trajectories: int, seed: int) -> str:
    """The report's command line as run (its essentials when called from Python)."""
    if Path(sys.argv[0]).name == "l2l":
        return shlex.join(["l2l", *sys.argv[1:]])
    return f"l2l eprop report --checkpoint {source} --trajectories {trajectories} --seed {seed}"


def _trained_by(state: dict) -> str:
    """The commands that trained ``state``, in order, each with the iteration it took over."""
    return ", then ".join(format_command(c) for c in command_history(commands_of(state), 0, ""))


def _checkpoint_section(state: dict, source: Path, encoding: str) -> list[str]:
    """Which checkpoint, how it was trained, and the study's full schedule."""
    config = state["config"]
    try:
        shown = source.resolve().relative_to(Path.cwd())
    except ValueError:
        shown = source
    return [
        "## The checkpoint",
        "",
        f"- file: `{shown}`; meta-trained by {_trained_by(state)}",
        (
            f"- seed {config['seed']}, **{state['iteration']:,} outer iterations** at batch "
            f"{config['batch']} ({state['iteration'] * config['batch']:,} trajectories), "
            f"{state['wall_time_s'] / 3600:.2f} h of training wall time (2-core CPU dev machine "
            "shared with other jobs, 1 torch thread)" + _chosen_by_validation(state)
        ),
        f"- position code of the LSG's input: **{encoding}**"
        + (
            " (16 one-hot regions per axis, the text's code)"
            if encoding == "onehot"
            else " (the authors' 16-bit code)"
        ),
        (
            "- the study's schedule is 100,000 iterations × 90 trajectories: "
            "`l2l eprop train --iterations 100000 --batch 90 --seed 0 --threads 1 --bf16-moments "
            "--run-dir runs/eprop-study` (its checkpoint is committed there, so a fresh machine "
            "resumes it) (100,000 × the batch-90 seconds per iteration of the speed section "
            "below; resumable; `torchrun --nproc-per-node N $(which l2l) eprop train …` splits "
            "each batch over processes)"
        ),
        "",
    ]


def _results_section(
    results: dict[str, EvaluationResult], state: dict, trajectories: int, seed: int
) -> list[str]:
    """The table of the held-out targets, and how far this checkpoint is from the study's."""
    return [
        f"## One-shot learning of {trajectories} held-out targets (seed {seed})",
        "",
        (
            "Mean ± std over trajectories; per trajectory the RMSE over its 250 steps. Targets are "
            "redrawn when they would leave the joint limits (SPEC §4a [interp]), so every target "
            "is executable. On each backend the trainee's θ_in and θ_rec (5 + 250 rows × 250 "
            "columns) sit on one core, both 250 ms runs use the core, and only changed cells are "
            "re-programmed for the update."
        ),
        "",
        *results_table(results),
        "",
        *goal_lines(results),
        (
            f"This checkpoint has seen {state['iteration'] / 100_000:.1%} of the study's "
            "iterations"
            + (
                f" (at a batch of {state['config']['batch']} instead of 90)"
                if state["config"]["batch"] != 90
                else ""
            )
            + "."
        ),
        "",
    ]


def _figures_section(figures: list[str]) -> list[str]:
    return [
        "## Figures",
        "",
        *[f"![{n}](figures/{n})" for n in figures],
        "",
        (
            "- `eprop_velocities.png`: target angular velocities of the first held-out trajectory "
            "with the trainee's output before and after the one-shot update (software and "
            "hardware; the study's Fig. 3e)."
        ),
        (
            "- `eprop_trajectories.png`: the end effector's 3-D path — target, software, "
            "hardware, and the simulated physical arm executing the hardware's commands (the "
            "study's Fig. 3f)."
        ),
        (
            "- `eprop_weights.png`: the trainee's weights as the core holds them before and after "
            "the update (first trajectory), normalised to the largest |w|, in five bins, "
            "cumulatively, and the changes of the re-programmed cells."
        ),
        "- `eprop_training.png`: meta-loss, ω and end-effector RMSE after the update during "
        "meta-training: on its batches (RMS over each batch, averaged over 10 iterations) and, "
        "dashed, on the fixed validation targets (`--val-every`; mean over the targets, as in "
        "the tables; runs record them from the first start with it on), dotted, the running "
        "average of the weights on the same targets (`--weight-average-decay`).",
        "",
    ]


INTERPRETATIONS = [
    "## Interpretations made here",
    "",
    (
        "- Kinematics, target generator (Wiener increments N(0, 0.065²), periodic Hann window of "
        "120 steps normalised to sum 1, integration step 0.01, base ±130°, shoulder ±70°) as in "
        "SPEC §4a. Hann padding: ⌊M/2⌋ = 60 zeros in front, the reversed last 59 values behind."
    ),
    (
        "- Position code: a one-hot neuron (and the clock) fires every 10th step (100 Hz), in "
        "phase with the clock; the workspace box that is split into 16 regions per axis is the "
        "range the tip reaches within the joint limits. Binary code: neuron k carries bit k of "
        "⌊(c + 1)·2^15⌋ and higher bits are dropped, as in the authors' code — with the shoulder "
        "raised the tip's z exceeds 1 m (up to 1.18 m, on about 15 % of targets) and wraps onto "
        "the codes of heights the arm never reaches."
    ),
    (
        "- Each trial starts from rest (v = z = 0, readout 0) in both runs. The LSG always runs "
        "in software on the host; the update uses the spikes and ψ of the hardware run."
    ),
    (
        "- The simulated physical arm is a damped second-order joint model (ω_n = 8 rad/s, "
        "ζ = 0.7, each command held 250 ms, 12-bit encoders) — a model of settling, not a fit to "
        "the real arm."
    ),
    "",
]
"""The page's last section: where the study leaves room, what this code chose."""


def write_report(
    output: str | os.PathLike[str] = "docs/results-eprop.md",
    *,
    checkpoint: str | os.PathLike[str] | None = None,
    backends: list[str] | None = None,
    trajectories: int = GATE_TRAJECTORIES,
    seed: int = 1234,
    device: str = "cpu",
    benchmark: str | os.PathLike[str] | None = None,
    study: str | os.PathLike[str] | None = None,
    authors: str | os.PathLike[str] | None = None,
    authors_trajectories: int = 256,
    authors_code: str | os.PathLike[str] | None = None,
    recipes: str | os.PathLike[str] | None = None,
) -> Path:
    """Evaluate ``checkpoint``, the study run's ``study`` on the same targets and the authors'
    imported weights ``authors`` on ``authors_trajectories`` targets, on software and
    ``backends``; plot, and write the page. The saved outputs of ``benchmarks/bench_eprop.py``
    (``benchmark``), ``benchmarks/eprop_recipes.py`` (``recipes``) and
    ``benchmarks/eprop_authors_code.py`` (``authors_code``) are quoted."""
    output = Path(output)
    source = Path(checkpoint) if checkpoint else BUNDLED
    state = read_checkpoint(source)
    registered = available_backends()
    chosen = backends or [b for b in DEFAULT_BACKENDS if b in registered]
    results = _evaluate_all(source, chosen, trajectories, seed, device)
    figures = write_figures(results, state.get("history", {}), output.parent / "figures")
    lines = [
        "# Natural e-prop: one-shot robot-arm learning — results",
        "",
        (
            f"Generated by `{_command(source, trajectories, seed)}` on "
            f"{platform.node() or 'this machine'} (torch {torch.__version__}, "
            f"{torch.get_num_threads()} CPU thread(s)). "
            "Machine: 2-core CPU dev machine, torch CPU build."
        ),
        "",
        *_checkpoint_section(state, source, results[SOFTWARE].encoding),
        *_results_section(results, state, trajectories, seed),
        *_figures_section(figures),
        *_study_section(study, chosen, trajectories, seed, device),
        *_authors_section(authors, chosen, authors_trajectories, seed, device, authors_code),
        *_recipes_section(recipes),
        *_speed(benchmark),
        *INTERPRETATIONS,
    ]
    output.parent.mkdir(parents=True, exist_ok=True)
    output.write_text("\n".join(lines))
    return output
