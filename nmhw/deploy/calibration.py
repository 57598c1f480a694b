"""Calibration on a batch of model inputs: input ranges before programming, output gains after.

*Input ranges.* The deployed model runs the batch once with exact host products (every layer
sees exactly what it sees in software) while each hardware layer records the largest |input| per
crossbar row. Each fragment's inputs are later divided by the largest range among its rows, so
they fill the DAC's [-1, 1] full scale without clipping on data like the batch. Without a batch,
fragments scale by each call's own range instead (dynamic ranges).

*Output gains.* Once programmed, every fragment on a core that digitises its outputs
(``output_bits``) is run on its own inputs from the batch at gains of ``OUTPUT_GAINS``
(``MVMCore.set_output_gain``: a narrower converter range, finer steps, earlier clipping), and
keeps the gain whose outputs are nearest the exact products (least squared error). Measured on
the core itself, so the choice accounts for everything the device does — a layer followed by a
ReLU loses little when its rare large outputs clip, and much when its many small ones round.
The measurement is most of a deployment's cost, so it is done in two rounds: every gain on a
spread quarter of the inputs (``SCREEN_VECTORS``), then the ``FINALISTS`` best on the other
inputs as well, chosen on all of them; a gain that loses the first round is off the optimum by
more than the measurement's noise. The inputs are recorded in the same pass as the ranges.
"""

from __future__ import annotations

import concurrent.futures
import functools
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
from torch import nn

from nmhw.core import MVMCore
from nmhw.deploy.loading import batch_slices
from nmhw.deploy.mapping import Fragment
from nmhw.deploy.progress import OnProgress, ProgressEvent
from nmhw.deploy.runtime import HardwareMVM, Mode
from nmhw.errors import ConfigError

DEFAULT_BATCH = 32
"""Samples in the default calibration batch."""

OUTPUT_GAINS = (1.0, 0.5, 0.75, 1.5, 2.0, 3.0, 4.0, 6.0, 8.0, 12.0, 16.0)
"""Output gains tried per fragment, about √2 apart and exact in float32; the backend's own range
(1) first: it stays unless another is strictly better."""

OUTPUT_CALIBRATION_VECTORS = 4096
"""Most input vectors per fragment that the output gains are measured on (spread over the batch)."""

SCREEN_VECTORS = 1024
"""Input vectors per fragment that every gain is tried on in the first round."""

FINALISTS = 3
"""Gains of the first round measured on all the inputs in the second."""


def calibrate(
    model: nn.Module,
    layers: Sequence[HardwareMVM],
    batch: torch.Tensor,
    *,
    record: bool = False,
    static_batch: int | None = None,
) -> None:
    """Measure input ranges on ``batch`` and set every layer's input scales from them; with
    ``record``, the layers whose output gains are measured keep their inputs for
    :func:`calibrate_output_gains` (``recorded=True``), which then needs no pass of its own.
    A model of ``static_batch`` size runs the batch in pieces of that size."""
    for layer in layers:
        layer.ranges = torch.zeros(layer.layer.in_rows)
    measured = _measured(layers) if record else []
    _run(model, dict.fromkeys(layers, "calibrate"), batch, measured, static_batch)
    for layer in layers:
        layer.set_input_ranges(layer.ranges)


def calibrate_output_gains(
    model: nn.Module,
    layers: Sequence[HardwareMVM],
    batch: torch.Tensor,
    *,
    recorded: bool = False,
    on_progress: OnProgress | None = None,
    static_batch: int | None = None,
) -> dict[str, list[float]]:
    """Set every fragment's output gain from ``batch`` (see the module doc); the gains chosen,
    per layer in fragment order (fragments on exact-output cores are left out). ``recorded``:
    :func:`calibrate` kept the batch's inputs already. ``on_progress`` hears of the column groups
    (the fragments sharing columns) as they are measured.

    Fragments that share columns of a core share their gain: it is chosen for the sum of their
    relative errors. If a measurement fails, the gains tried on those columns are undone."""

    def report(done: int, total: int | None, finished: bool = False) -> None:
        if on_progress is not None:
            on_progress(ProgressEvent("output_gains", done, total, "column groups", None, finished))

    report(0, None)
    measured = _measured(layers)
    if not measured:
        report(0, None, finished=True)
        return {}
    if not recorded:
        _run(model, dict.fromkeys(layers, "software"), batch, measured, static_batch)
    probes = []
    for hw in measured:
        inputs = torch.cat(hw.recorded or [torch.empty(0, hw.layer.in_rows)])
        hw.recorded = None
        if inputs.shape[0] > OUTPUT_CALIBRATION_VECTORS:
            inputs = inputs[
                torch.linspace(0, inputs.shape[0] - 1, OUTPUT_CALIBRATION_VECTORS).round().long()
            ]
        matrix = hw.programmed_matrix()
        for f in hw.plan.fragments:
            if hw.cores[f.core].describe().output_bits is not None:
                x, _ = hw.fragment_inputs(f, inputs)
                block = matrix[f.rows[0] : f.rows[1], f.cols[0] : f.cols[1]]
                probes.append(_Probe.of(hw, f, x, x @ block))
    groups = _column_groups(probes)
    report(0, len(groups))
    # each core measures its groups on its own worker thread, as it runs its fragments
    futures = measured[0].executor.submit(
        [
            (group[0].fragment.core, functools.partial(_best_gain, core, cols, group))
            for core, cols, group in groups
        ]
    )
    for done, _ in enumerate(concurrent.futures.as_completed(futures), 1):
        report(done, len(groups))
    chosen: dict[tuple[str, tuple[int, int]], float] = {}
    for (_, _, group), future in zip(groups, futures, strict=True):
        chosen.update(((p.hw.plan.name, p.fragment.index), future.result()) for p in group)
    report(len(groups), len(groups), finished=True)
    return {
        hw.plan.name: [
            chosen[(hw.plan.name, f.index)]
            for f in hw.plan.fragments
            if (hw.plan.name, f.index) in chosen
        ]
        for hw in measured
    }


def _measured(layers: Sequence[HardwareMVM]) -> list[HardwareMVM]:
    """The layers with a fragment on a core that digitises its outputs."""
    return [
        hw
        for hw in layers
        if any(hw.cores[c].describe().output_bits is not None for c in hw.plan.cores)
    ]


class _Probe(NamedTuple):
    """A fragment, its inputs from the batch (scaled as on the core) and their exact products."""

    hw: HardwareMVM
    fragment: Fragment
    x: torch.Tensor
    exact: torch.Tensor
    exact_sq: float  # the exact products' summed squares

    @classmethod
    def of(
        cls, hw: HardwareMVM, fragment: Fragment, x: torch.Tensor, exact: torch.Tensor
    ) -> _Probe:
        return cls(hw, fragment, x, exact, float(exact.square().sum(dtype=torch.float64)))

    def split(self) -> tuple[_Probe, _Probe | None]:
        """The first round's spread share of the inputs, and the rest (None if nothing is left)."""
        n = self.x.shape[0]
        if n <= SCREEN_VECTORS:
            return self, None
        screen = torch.zeros(n, dtype=torch.bool)
        screen[torch.linspace(0, n - 1, SCREEN_VECTORS).round().long()] = True
        return (
            self.of(self.hw, self.fragment, self.x[screen], self.exact[screen]),
            self.of(self.hw, self.fragment, self.x[~screen], self.exact[~screen]),
        )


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
    """The gain of ``OUTPUT_GAINS`` with the least summed relative squared error of the probes'
    outputs (two rounds, see the module doc), set on ``cols``. Measuring leaves the columns'
    gains as they were (``MVMCore.matvec_at_gains``), so a failed measurement changes none."""
    first, rest = zip(*(p.split() for p in probes), strict=True)
    errors = dict(zip(OUTPUT_GAINS, _squared_errors(core, OUTPUT_GAINS, first), strict=True))
    if any(r is not None for r in rest):
        best_first = sorted(OUTPUT_GAINS, key=lambda g: _relative(errors[g]))[:FINALISTS]
        finalists = [g for g in OUTPUT_GAINS if g in best_first]  # the earliest of equals wins
        more = _squared_errors(core, finalists, rest)
        errors = {g: errors[g] + e for g, e in zip(finalists, more, strict=True)}
    best = min(errors, key=lambda g: _relative(errors[g]))  # ties: the first, 1 before others
    core.set_output_gain(best, cols=cols)
    return best


def _squared_errors(
    core: MVMCore, gains: Sequence[float], probes: Sequence[_Probe | None]
) -> list[torch.Tensor]:
    """Per gain, per probe the summed squared error of its outputs and the summed squared
    exact products, (probes, 2) in float64; zeros for a missing probe."""
    sums = torch.zeros(len(gains), len(probes), 2, dtype=torch.float64)
    for i, p in enumerate(probes):
        if p is not None:
            f = p.fragment
            outputs = core.matvec_at_gains(p.x, gains, rows=f.core_rows, cols=f.core_cols)
            for k, y in enumerate(outputs):
                sums[k, i, 0] = float((y.cpu() - p.exact).square_().sum(dtype=torch.float64))
                sums[k, i, 1] = p.exact_sq
    return list(sums)


def _relative(sums: torch.Tensor) -> float:
    """The probes' relative squared errors, summed."""
    return float((sums[:, 0] / sums[:, 1].clamp_min(1e-30)).sum())


def _run(
    model: nn.Module,
    modes: Mapping[HardwareMVM, Mode],
    batch: torch.Tensor,
    record: Sequence[HardwareMVM] = (),
    static_batch: int | None = None,
) -> None:
    """Run ``batch`` through ``model`` (in pieces of ``static_batch``), each layer in its mode
    (all of them host modes); the ``record`` layers keep their inputs in ``recorded``."""
    pieces = batch_slices(batch, static_batch)
    for layer, mode in modes.items():
        layer.mode = mode
    for layer in record:
        layer.recorded = []
    try:
        with torch.no_grad():
            for piece in pieces:
                model(piece)
    except (RuntimeError, ValueError, TypeError, IndexError) as exc:
        for layer in record:
            layer.recorded = None
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(
            f"the model cannot run on the calibration batch of shape {tuple(batch.shape)} "
            f"({first}); give inputs of the shape the model expects"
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
