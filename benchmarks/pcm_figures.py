"""Figures of the ``pcm`` backend for ``docs/pcm.md``; prints the numbers behind them.

    python benchmarks/pcm_figures.py --out docs/figures [--seed 0]

* ``pcm_programming_error.png`` — polarity conductance after program-and-verify minus its target,
  against the target, with the published σ_prog, for both presets;
* ``pcm_mvm_error_vs_time.png`` — relative MVM error of a 256 × 256 array (weights and inputs
  uniform in [−1, 1]) from 1 s to 1 year after programming, with and without ``drift_correct()``,
  both presets, next to aihwkit's PCMLike anchor (6.3 % fresh, 34.8 % after a day, 11.3 % with
  global drift compensation);
* a table of the fresh error with noise sources switched off, next to the fits' analytic value.
"""

from __future__ import annotations

import argparse
import itertools
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
import torch

from backends.pcm.config import PRESETS
from nmhw import create_core
from nmhw.metrics import relative_error

YEAR_S = 365 * 86400.0
AIHWKIT_ANCHOR = {"fresh": 0.063, "day": 0.348, "day_compensated": 0.113}
"""aihwkit PCMLikeNoiseModel with global drift compensation on a 256 × 256 MVM (issue 3)."""


def _uniform(shape, gen):
    return torch.rand(shape, generator=gen) * 2 - 1


def programming_error(out: Path, seed: int) -> list[str]:
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=False)
    lines = [
        "| preset | target G/g_max | measured σ (µS) | published σ_prog (µS) |",
        "|---|---:|---:|---:|",
    ]
    for ax, (name, p) in zip(axes, sorted(PRESETS.items()), strict=True):
        core = create_core("pcm", seed=seed, preset=name)
        w = _uniform(core.shape, torch.Generator().manual_seed(seed + 1))
        core.program(w)
        pair = core.g_prog_uS.view(2, 2, *core.shape).sum(1)
        achieved = torch.where(w > 0, pair[0], pair[1]).flatten()
        x = (w.abs() / w.abs().amax(0, keepdim=True)).flatten()
        target = x * p.g_max_uS
        err = achieved - target
        pick = torch.randperm(x.numel(), generator=torch.Generator().manual_seed(seed))[:6000]
        ax.scatter(
            target[pick], err[pick], s=2, alpha=0.3, color="tab:blue", label="devices (6,000 cells)"
        )
        grid = torch.linspace(0, 1, 101)
        sig = p.prog_sigma_uS(grid)
        ax.plot(grid * p.g_max_uS, sig, "k-", label="published ±σ_prog")
        ax.plot(grid * p.g_max_uS, -sig, "k-")
        edges = torch.linspace(0, 1, 11)
        centers, measured = [], []
        for lo, hi in itertools.pairwise(edges):
            sel = (x >= lo) & (x < hi)
            centers.append(float((lo + hi) / 2 * p.g_max_uS))
            measured.append(float(err[sel].std()))
            mid = (lo + hi) / 2
            fit = float(p.prog_sigma_uS(mid))
            lines.append(f"| {name} | {float(mid):.2f} | {measured[-1]:.3f} | {fit:.3f} |")
        ax.plot(centers, measured, "o", color="tab:red", label="measured σ per bin")
        ax.plot(centers, [-m for m in measured], "o", color="tab:red")
        ax.set(
            title=f"{name}: g_max {p.g_max_uS} µS",
            xlabel="target conductance of the polarity (µS)",
            ylabel="programmed − target (µS)",
        )
        ax.legend(fontsize=8, loc="lower left")
    fig.tight_layout()
    fig.savefig(out / "pcm_programming_error.png", dpi=120)
    plt.close(fig)
    return lines


def error_vs_time(out: Path, seed: int) -> list[str]:
    times = [
        1.0,
        3.0,
        10.0,
        30.0,
        100.0,
        300.0,
        1e3,
        3e3,
        1e4,
        3e4,
        86400.0,
        3e5,
        1e6,
        3e6,
        1e7,
        YEAR_S,
    ]
    gen = torch.Generator().manual_seed(seed + 2)
    w, x = _uniform((256, 256), gen), _uniform((256, 256), gen)
    ideal = x @ w
    curves = {}
    for name in sorted(PRESETS):
        plain = create_core("pcm", seed=seed, preset=name)
        corrected = create_core("pcm", seed=seed, preset=name)
        plain.program(w)
        corrected.program(w)
        fresh = relative_error(plain.matvec(x), ideal)
        rows = []
        for t in times:
            for core in (plain, corrected):
                core.advance_time(float(t) - core.time_s)
            corrected.drift_correct()
            rows.append(
                (relative_error(plain.matvec(x), ideal), relative_error(corrected.matvec(x), ideal))
            )
        curves[name] = (fresh, np.array(rows))
    fig, ax = plt.subplots(figsize=(7, 4.5))
    colors = {"hermes": "tab:orange", "pcmlike": "tab:blue"}
    for name, (_fresh, rows) in curves.items():
        ax.plot(times, 100 * rows[:, 0], "-", color=colors[name], label=f"{name}, uncorrected")
        ax.plot(times, 100 * rows[:, 1], "--", color=colors[name], label=f"{name}, drift_correct()")
    a = AIHWKIT_ANCHOR
    ax.plot([1.0], [100 * a["fresh"]], "k*", ms=10, label="aihwkit PCMLike anchor")
    ax.plot([86400.0, 86400.0], [100 * a["day"], 100 * a["day_compensated"]], "k*", ms=10)
    ax.axvline(86400.0, color="grey", lw=0.5)
    ax.set(
        xscale="log",
        xlabel="time since programming (s)",
        ylabel="relative MVM error (%)",
        title="256 × 256 MVM, weights and inputs uniform in [−1, 1]",
    )
    ax.legend(fontsize=8)
    fig.tight_layout()
    fig.savefig(out / "pcm_mvm_error_vs_time.png", dpi=120)
    plt.close(fig)
    lines = [
        "| time since programming | "
        + " | ".join(f"{n} uncorrected | {n} corrected" for n in curves)
        + " |",
        "|---:|" + "---:|" * (2 * len(curves)),
    ]
    lines.append(
        "| 0 (fresh) | " + " | ".join(f"{100 * f:.1f} % | – " for f, _ in curves.values()) + "|"
    )
    for i, t in enumerate(times):
        cells = " | ".join(
            f"{100 * r[i, 0]:.1f} % | {100 * r[i, 1]:.1f} %" for _, r in curves.values()
        )
        lines.append(f"| {t:.6g} s | {cells} |")
    return lines


def error_budget(seed: int) -> list[str]:
    """Fresh MVM error with noise sources switched off, and the fits' analytic expectation
    sqrt(E[σ_w²]/E[w²]) for x = |w| uniform in [0, 1] (programming noise + read noise at t0)."""
    gen = torch.Generator().manual_seed(seed + 2)
    w, x_in = _uniform((256, 256), gen), _uniform((256, 256), gen)
    ideal = x_in @ w
    variants = {
        "full model": {},
        "read_noise_scale=0": {"read_noise_scale": 0.0},
        "prog_noise_scale=0": {"prog_noise_scale": 0.0},
        "both 0 (DAC, ADC, verify window)": {"read_noise_scale": 0.0, "prog_noise_scale": 0.0},
    }
    lines = [
        "| fresh MVM error | " + " | ".join(sorted(PRESETS)) + " |",
        "|---|" + "---:|" * len(PRESETS),
    ]
    for label, kw in variants.items():
        cells = []
        for name in sorted(PRESETS):
            core = create_core("pcm", seed=seed, preset=name, **kw)
            core.program(w)
            cells.append(f"{100 * relative_error(core.matvec(x_in), ideal):.1f} %")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    for label, with_read in (
        ("fit, programming only (analytic)", False),
        ("fit, programming + read at t0 (analytic)", True),
    ):
        cells = []
        for name in sorted(PRESETS):
            p = PRESETS[name]
            x = torch.linspace(0.0, 1.0, 20001)
            var = (p.prog_sigma_uS(x) / p.g_max_uS).square()
            if with_read:
                var = var + (x * p.read_q(x)).square() * float(
                    np.log((p.t0_s + p.t_read_s) / (2 * p.t_read_s))
                )
            cells.append(f"{100 * float((3 * var.mean()).sqrt()):.1f} %")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    return lines


def main() -> None:
    ap = argparse.ArgumentParser(description="figures of the pcm backend")
    ap.add_argument("--out", type=Path, default=Path("docs/figures"))
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    torch.set_num_threads(1)
    args.out.mkdir(parents=True, exist_ok=True)
    tables = (
        programming_error(args.out, args.seed),
        error_vs_time(args.out, args.seed),
        error_budget(args.seed),
    )
    for line in [line for table in tables for line in table + [""]]:
        print(line)


if __name__ == "__main__":
    main()
