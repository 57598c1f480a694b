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
from collections.abc import Sequence

import torch
from torch import nn

from nmhw.deploy.runtime import HardwareMVM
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
    _run(model, layers, batch, "calibrate")
    for layer in layers:
        layer.set_input_ranges(layer.ranges)


def calibrate_output_gains(model: nn.Module, layers: Sequence[HardwareMVM], batch: torch.Tensor) -> dict[str, list[float]]:
    """Set every fragment's output gain from ``batch`` (see the module doc); the gains chosen,
    per layer in fragment order (layers on exact-output cores are left out)."""
    measured = [hw for hw in layers if any(hw.cores[c].describe().output_bits is not None for c in hw.plan.cores)]
    if not measured:
        return {}
    _run(model, layers, batch, "record")
    recorded = {id(hw): torch.cat(hw.recorded) for hw in measured}
    for hw in layers:
        hw.recorded = []
    chosen = {}
    for hw in measured:
        inputs = recorded.pop(id(hw))
        step = max(1, inputs.shape[0] // OUTPUT_CALIBRATION_VECTORS)
        inputs = inputs[::step][:OUTPUT_CALIBRATION_VECTORS]
        matrix = hw.programmed_matrix()
        gains = []
        for f in hw.plan.fragments:
            core = hw.cores[f.core]
            if core.describe().output_bits is None:
                continue
            x, _ = hw.fragment_inputs(f, inputs)
            exact = x @ matrix[f.rows[0] : f.rows[1], f.cols[0] : f.cols[1]]
            best_gain, best_error = 1.0, math.inf
            for gain in OUTPUT_GAINS:
                core.set_output_gain(gain, cols=f.core_cols)
                y = core.matvec(x, rows=f.core_rows, cols=f.core_cols).cpu()
                error = float((y - exact).square().mean())
                if error < best_error:
                    best_gain, best_error = gain, error
            core.set_output_gain(best_gain, cols=f.core_cols)
            gains.append(best_gain)
        chosen[hw.plan.name] = gains
    return chosen


def _run(model: nn.Module, layers: Sequence[HardwareMVM], batch: torch.Tensor, mode: str) -> None:
    """Run ``batch`` through ``model`` with ``layers`` in ``mode`` (exact host products)."""
    for layer in layers:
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
        for layer in layers:
            layer.mode = "hardware"


def default_batch(
    sample_shape: Sequence[int], n: int = DEFAULT_BATCH, seed: int = 0
) -> torch.Tensor:
    """``n`` samples uniform in [0, 1): image-like inputs, as the study's Omniglot images are."""
    g = torch.Generator().manual_seed(seed)
    return torch.rand((n, *sample_shape), generator=g)
