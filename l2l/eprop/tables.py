"""Markdown tables of e-prop evaluations beside the study's figures, and the goal they meet."""

from __future__ import annotations

import torch

from l2l.eprop.evaluate import SOFTWARE, EvaluationResult
from nmhw.registry import BackendSpec

STUDY = {  # SPEC §4, 4 test trajectories: (mean, std) of ω base, ω shoulder, end effector, robot
    "software (32 bit)": ((0.0381, 0.0070), (0.0363, 0.0057), (2.21, 1.10), None),
    "PCM hardware": ((0.1274, 0.0811), (0.0668, 0.0079), (6.69, 3.40), (7.82, 2.50)),
}
DIGITS = (4, 4, 2)
"""Decimals of ω base, ω shoulder [rad/s] and the end effector [cm] in every table."""
GOAL = {
    SOFTWARE: (0.045, 0.045, 2.5),
    "pcm": tuple(mean for mean, _ in STUDY["PCM hardware"][:3]),
}
"""Issue 16's goal for meta-trained weights after the update: ω base, shoulder [rad/s], end
effector on the kinematic arm [cm]; pcm at or below the study's hardware."""


def study_cells(name: str) -> tuple[str, str, str, str]:
    """The study's row ``name`` as table cells: ω base, ω shoulder, end effector, real robot."""
    *figures, robot = STUDY[name]
    b, s, cm = (f"{m:.{d}f} ± {sd:.{d}f}" for (m, sd), d in zip(figures, DIGITS, strict=True))
    return b, s, cm, "—" if robot is None else f"{robot[0]:.2f} ± {robot[1]:.2f} (real robot)"


def _pm(t: torch.Tensor, digits: int) -> str:
    std = float(t.std(unbiased=len(t) > 1))
    return f"{float(t.mean()):.{digits}f} ± {std:.{digits}f}"


def results_table(results: dict[str, EvaluationResult]) -> list[str]:
    """Before and after the update on each backend, mean ± std over targets, and the study's."""
    rows = [
        (
            "| run | ω RMSE base [rad/s] | ω RMSE shoulder [rad/s] "
            "| end effector, kinematic arm [cm] | end effector, simulated robot [cm] "
            "| devices re-programmed per update |"
        ),
        "|---|---|---|---|---|---|",
    ]
    for name, r in results.items():
        for before in (True, False):
            vel = r.rmse_velocity(before=before)
            label = f"{name}, {'before' if before else 'after'} the update"
            devices = (
                "—"
                if before or name == SOFTWARE
                else f"{float(r.devices_reprogrammed.float().mean()):,.0f}"
            )
            rows.append(
                f"| {label} | {_pm(vel[:, 0], 4)} | {_pm(vel[:, 1], 4)} | "
                f"{_pm(r.rmse_position_cm('kinematic', before), 2)} | "
                f"{_pm(r.rmse_position_cm('physical', before), 2)} | {devices} |"
            )
    for name in STUDY:
        b, s, cm, robot = study_cells(name)
        rows.append(f"| study: {name} | {b} | {s} | {cm} | {robot} | — |")
    soft = results[SOFTWARE]
    moved, target = soft.omega_rms(before=True).mean(0), soft.target_omega_rms().mean(0)
    before = soft.rmse_velocity(before=True).mean(0)
    rows += [
        "",
        (
            f"Before the update (no prior for the target; in the study the arm barely moves and "
            f"its RMSE is ≈ 0.6 rad/s): the software trainee's RMSE is {before[0]:.3f} / "
            f"{before[1]:.3f} rad/s (base / shoulder), against {target[0]:.3f} / {target[1]:.3f} "
            f"rad/s for an arm that does not move at all (the targets' RMS); it commands an ω RMS "
            f"of {moved[0]:.3f} / {moved[1]:.3f} rad/s, {moved[0] / target[0]:.0%} / "
            f"{moved[1] / target[1]:.0%} of the targets' motion, the same for every target "
            "(the trainee sees only the clock)."
        ),
    ]
    return rows


def goal_lines(results: dict[str, EvaluationResult]) -> list[str]:
    """Whether the table's means, as it prints them, meet :data:`GOAL`, figure by figure."""
    lines = []
    for label, r in results.items():
        goal = GOAL.get(BackendSpec.parse(label).name)
        if goal is None:
            continue
        means = (*r.rmse_velocity(before=False).mean(0), r.rmse_position_cm("kinematic").mean())
        shown = [round(float(m), d) for m, d in zip(means, DIGITS, strict=True)]
        marks = [
            f"{m:.{d}f} {'≤' if m <= g else '>'} {g:.{d}f}"
            for m, g, d in zip(shown, goal, DIGITS, strict=True)
        ]
        met = all(m <= g for m, g in zip(shown, goal, strict=True))
        lines.append(
            f"- {label}: base {marks[0]} rad/s, shoulder {marks[1]} rad/s, end effector "
            f"{marks[2]} cm: **{'met' if met else 'not met'}**"
        )
    return (
        [
            "The goal for meta-trained weights (issue 16): in software ≤ 0.045 rad/s per joint "
            "and ≤ 2.5 cm; on `pcm` at or below the study's hardware (its 4 trajectories). "
            "Means after the update, the end effector on the kinematic arm:",
            "",
            *lines,
            "",
        ]
        if lines
        else []
    )
