"""Calibration on a batch of model inputs: input ranges before programming, output gains after.

*Input ranges.* The deployed model runs the batch once with exact host products (every layer
sees exactly what it sees in software) while each hardware layer records the largest |input| per
crossbar row. Each fragment's inputs are later divided by the largest range among its rows, so
they fill the DAC's [-1, 1] full scale without clipping on data like the batch. Without a batch,
fragments scale by each call's own range instead (dynamic ranges).

*Output gains.* Once programmed, every fragment on a core that digitises its outputs
(``output_bits``) is run on its own inputs from the batch at each gain of ``OUTPUT_GAINS``
(``MVMCore.set_output_gain``: a narrower converter range, finer steps, earlier clipping), and
keeps the gain whose outputs are nearest the exact products (least squared error). Measured on
the core itself, so the choice accounts for everything the device does — a layer followed by a
ReLU loses little when its rare large outputs clip, and much when its many small ones round.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
from torch import nn

from nmhw.core import MVMCore
from nmhw.deploy.mapping import Fragment
from nmhw.deploy.runtime import HardwareMVM, Mode
from nmhw.errors import ConfigError

DEFAULT_BATCH = 32
"""Samples in the default calibration batch."""

OUTPUT_GAINS = (1.0, 0.5, 0.75, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
"""Output gains tried per fragment, about √2 apart and exact in float32; the backend's own range
(1) first: it stays unless another is strictly better."""

OUTPUT_CALIBRATION_VECTORS = 4096
"""Most input vectors per fragment that the output gains are measured on (spread over the batch)."""


def calibrate(model: nn.Module, layers: Sequence[HardwareMVM], batch: torch.Tensor) -> None:
    """Measure input ranges on ``batch`` and set every layer's input scales from them."""
    for layer in layers:
        layer.ranges = torch.zeros(layer.layer.in_rows)
    _run(model, dict.fromkeys(layers, "calibrate"), batch)
    for layer in layers:
        layer.set_input_ranges(layer.ranges)


def calibrate_output_gains(model: nn.Module, layers: Sequence[HardwareMVM], batch: torch.Tensor) -> dict[str, list[float]]:
    """Set every fragment's output gain from ``batch`` (see the module doc); the gains chosen,
    per layer in fragment order (fragments on exact-output cores are left out).

    Fragments that share columns of a core share their gain: it is chosen for the sum of their
    relative errors. If a measurement fails, the gains tried on those columns are undone."""
    measured = [hw for hw in layers if any(hw.cores[c].describe().output_bits is not None for c in hw.plan.cores)]
    if not measured:
        return {}
    _run(model, {hw: "record" if hw in measured else "software" for hw in layers}, batch)
    probes = []
    for hw in measured:
        inputs = torch.cat(hw.recorded)
        hw.recorded = []
        if inputs.shape[0] > OUTPUT_CALIBRATION_VECTORS:
            inputs = inputs[torch.linspace(0, inputs.shape[0] - 1, OUTPUT_CALIBRATION_VECTORS).round().long()]
        matrix = hw.programmed_matrix()
        for f in hw.plan.fragments:
            if hw.cores[f.core].describe().output_bits is not None:
                x, _ = hw.fragment_inputs(f, inputs)
                probes.append(_Probe(hw, f, x, x @ matrix[f.rows[0] : f.rows[1], f.cols[0] : f.cols[1]]))
    chosen: dict[tuple[str, tuple[int, int]], float] = {}
    for core, cols, group in _column_groups(probes):
        gain = _best_gain(core, cols, group)
        chosen.update(((p.hw.plan.name, p.fragment.index), gain) for p in group)
    return {
        hw.plan.name: [chosen[(hw.plan.name, f.index)] for f in hw.plan.fragments if (hw.plan.name, f.index) in chosen]
        for hw in measured
    }


class _Probe(NamedTuple):
    """A fragment, its inputs from the batch (scaled as on the core) and their exact products."""

    hw: HardwareMVM
    fragment: Fragment
    x: torch.Tensor
    exact: torch.Tensor


def _column_groups(probes: list[_Probe]) -> list[tuple[MVMCore, tuple[int, int], list[_Probe]]]:
    """The probes grouped by the columns they share: (core, column span, probes)."""
    groups: list[tuple[int, list[int], list[_Probe]]] = []
    for p in sorted(probes, key=lambda p: (p.fragment.core, p.fragment.col)):
        start, stop = p.fragment.core_cols
        if groups and groups[-1][0] == p.fragment.core and start < groups[-1][1][1]:
            groups[-1][1][1] = max(groups[-1][1][1], stop)
            groups[-1][2].append(p)
        else:
            groups.append((p.fragment.core, [start, stop], [p]))
    return [(group[0].hw.cores[c], (span[0], span[1]), group) for c, span, group in groups]


def _best_gain(core: MVMCore, cols: tuple[int, int], probes: list[_Probe]) -> float:
    """Try each of ``OUTPUT_GAINS`` on ``cols`` and keep the one with the least summed relative
    squared error of the probes' outputs; the columns' previous gains if a measurement fails."""
    previous = core.output_gain[cols[0] : cols[1]]
    best_gain, best_error = 1.0, math.inf
    try:
        for gain in OUTPUT_GAINS:
            core.set_output_gain(gain, cols=cols)
            error = 0.0
            for p in probes:
                f = p.fragment
                y = core.matvec(p.x, rows=f.core_rows, cols=f.core_cols).cpu()
                error += float((y - p.exact).square().mean() / p.exact.square().mean().clamp_min(1e-30))
            if error < best_error:
                best_gain, best_error = gain, error
    except BaseException:
        core.set_output_gain(previous, cols=cols)
        raise
    core.set_output_gain(best_gain, cols=cols)
    return best_gain


def _run(model: nn.Module, modes: Mapping[HardwareMVM, Mode], batch: torch.Tensor) -> None:
    """Run ``batch`` through ``model``, each layer in its mode (all of them host modes)."""
    for layer, mode in modes.items():
        layer.mode = mode
    try:
        with torch.no_grad():
            model(batch)
    except (RuntimeError, ValueError, TypeError, IndexError) as exc:
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(
            f"the model cannot run on the calibration batch of shape {tuple(batch.shape)} ({first}); "
            "give inputs of the shape the model expects"
        ) from None
    finally:
        for layer in modes:
            layer.mode = "hardware"


def default_batch(
    sample_shape: Sequence[int], n: int = DEFAULT_BATCH, seed: int = 0
) -> torch.Tensor:
    """``n`` samples uniform in [0, 1): image-like inputs, as the study's Omniglot images are."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand((n, *sample_shape), generator=g)
