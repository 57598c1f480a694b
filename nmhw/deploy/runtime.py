"""Runtime: hardware modules whose products run on the cores, the cores run side by side.

A :class:`HardwareMVM` replaces one Linear/Conv layer. Per call it turns its input into crossbar
inputs (im2col for convolutions), and for every fragment scales the fragment's inputs into the
DAC range [-1, 1] by the fragment's input scale ``s`` (calibrated, or the batch's own max |x|
when uncalibrated), runs ``core.matvec`` on the fragment's region and multiplies by ``s``
again. Partial results are summed over row fragments and concatenated over column fragments.

The bias row is driven by the constant input ``β = s_b / s`` and holds ``b / s_b``, where
``s_b`` is the scale the bias row was programmed with (the calibrated scale of its fragment, so
``β = 1``, full scale; 1 when uncalibrated, then ``s ≥ s_b`` keeps ``β ≤ 1``):
``s · β · b / s_b = b``.

A core is one array that does one MVM at a time, so an :class:`Executor` runs each core's
fragments on that core's own worker thread; fragments on different cores overlap (torch
releases the GIL inside matmuls). ``parallel = False`` runs the same mapping core after core.
Hardware modules are not differentiable: no autograd flows through the cores.
"""

from __future__ import annotations

import functools
from collections.abc import Callable, Sequence
from concurrent.futures import Future, ThreadPoolExecutor
from typing import Literal, TypeVar

import torch
from pydantic import BaseModel, ConfigDict
from torch import nn

from nmhw.core import MVMCore
from nmhw.deploy.layers import MVMLayer
from nmhw.deploy.mapping import Fragment, LayerPlan

T = TypeVar("T")

PIPELINE_CHUNKS = 4
"""Most slices a convolution's batch is cut into, so host im2col overlaps the cores' MVMs."""

PIPELINE_MIN_SAMPLES = 32
"""Fewest samples per slice (smaller batches run in one piece)."""

Mode = Literal["hardware", "software", "calibrate"]
"""``hardware``: products on the cores; ``software``: exact host products (the reference);
``calibrate``: software, recording the input ranges."""


class Executor:
    """Runs jobs on their cores: one worker thread per core, or inline when not parallel."""

    def __init__(self, n_cores: int, parallel: bool = True) -> None:
        self.parallel = parallel
        self._pools: list[ThreadPoolExecutor | None] = [None] * n_cores

    def submit(self, jobs: Sequence[tuple[int, Callable[[], T]]]) -> list[Future[T]]:
        """Start the jobs (each on its core's thread, in order per core); inline when not
        parallel."""
        if self.parallel and len({core for core, _ in jobs}) > 1:
            return [self._pool(core).submit(job) for core, job in jobs]
        done = []
        for _, job in jobs:
            future: Future[T] = Future()
            future.set_result(job())
            done.append(future)
        return done

    def _pool(self, core: int) -> ThreadPoolExecutor:
        pool = self._pools[core]
        if pool is None:
            pool = self._pools[core] = ThreadPoolExecutor(1, thread_name_prefix=f"nmhw-core{core}")
        return pool

    def close(self) -> None:
        for pool in self._pools:
            if pool is not None:
                pool.shutdown(wait=True)
        self._pools = [None] * len(self._pools)


class LayerProgramReport(BaseModel):
    """What programming one layer's fragments did, summed over its cores."""

    model_config = ConfigDict(frozen=True)

    layer: str
    fragments: int
    cells_programmed: int
    devices_programmed: int


class HardwareMVM(nn.Module):
    """A Linear/Conv1d/Conv2d layer whose matrix lives on crossbar cores (see module doc)."""

    def __init__(
        self, layer: MVMLayer, plan: LayerPlan, cores: Sequence[MVMCore], executor: Executor
    ) -> None:
        super().__init__()
        self.layer = layer
        self.plan = plan
        self.cores = list(cores)
        self.executor = executor
        self.matrix = layer.matrix()  # programming targets, weight units, bias row unscaled
        self.input_scales: dict[int, float] | None = None  # per row block; None: dynamic
        self.mode: Mode = "hardware"
        self.ranges = torch.zeros(layer.in_rows)
        self.recorded: list[torch.Tensor] | None = None  # while a list, host modes keep the inputs

    # ------------------------------------------------------------------ calibration
    @functools.cached_property
    def exact_inputs(self) -> bool:
        """Whether all this layer's cores take exact inputs (no DAC): then inputs go unscaled."""
        return all(self.cores[c].describe().input_bits is None for c in self.plan.cores)

    @property
    def bias_scale(self) -> float:
        """``s_b``: the scale the bias row is programmed with."""
        if self.input_scales is None:
            return 1.0
        return self.input_scales[self.plan.fragments[-1].index[0]]

    def set_input_ranges(self, ranges: torch.Tensor | None) -> None:
        """Per-row-block input scales from per-row max |x| (None: dynamic ranges)."""
        if ranges is None or self.exact_inputs:
            self.input_scales = (
                None
                if ranges is None
                else dict.fromkeys((f.index[0] for f in self.plan.fragments), 1.0)
            )
            return
        scales = {}
        for f in self.plan.fragments:
            block = ranges[f.rows[0] : min(f.rows[1], self.layer.in_rows)]
            top = float(block.max()) if block.numel() else 0.0
            scales[f.index[0]] = top if top > 0 else 1.0
        self.input_scales = scales

    # ------------------------------------------------------------------ programming
    def programmed_matrix(self) -> torch.Tensor:
        m = self.matrix.clone()
        if self.layer.bias is not None:
            m[-1] /= self.bias_scale
        return m

    def program(
        self, *, only_changed: bool = True, on_fragment: Callable[[int], None] | None = None
    ) -> LayerProgramReport:
        """Write every fragment of ``matrix`` to its region (only changed cells by default)."""
        m = self.programmed_matrix()
        cells = devices = 0
        for f in self.plan.fragments:
            block = m[f.rows[0] : f.rows[1], f.cols[0] : f.cols[1]]
            report = self.cores[f.core].program(
                block, row=f.row, col=f.col, only_changed=only_changed
            )
            cells += report.cells_programmed
            devices += report.devices_programmed
            if on_fragment is not None:
                on_fragment(f.cells)
        return LayerProgramReport(
            layer=self.plan.name,
            fragments=len(self.plan.fragments),
            cells_programmed=cells,
            devices_programmed=devices,
        )

    def read_matrix(self) -> torch.Tensor:
        """The crossbar matrix as the cores hold it now, in weight units (bias row rescaled)."""
        m = torch.empty(self.plan.rows, self.plan.cols)
        for f in self.plan.fragments:
            m[f.rows[0] : f.rows[1], f.cols[0] : f.cols[1]] = (
                self.cores[f.core].read(rows=f.core_rows, cols=f.core_cols).cpu()
            )
        if self.layer.bias is not None:
            m[-1] *= self.bias_scale
        return m

    # ------------------------------------------------------------------ running
    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = x.detach()
        if self.mode != "hardware":
            inputs, fold = self.layer.inputs(x)
            return fold(self._on_host(inputs.to(torch.float32))).to(x.dtype)
        # Pipelined: while the cores work on one slice of the batch, the host unfolds the next.
        chunks = (
            min(PIPELINE_CHUNKS, max(1, x.shape[0] // PIPELINE_MIN_SAMPLES))
            if self.layer.op != "linear"
            else 1
        )
        pending = []
        for part in x.chunk(chunks):
            inputs, fold = self.layer.inputs(part)
            inputs = inputs.to(torch.float32)
            pending.append((fold, inputs, self._submit(inputs)))
        ys = [fold(self._combine(inputs, futures)) for fold, inputs, futures in pending]
        return (ys[0] if len(ys) == 1 else torch.cat(ys)).to(x.dtype)

    def _on_host(self, inputs: torch.Tensor) -> torch.Tensor:
        if self.mode == "calibrate" and inputs.numel():
            self.ranges = torch.maximum(self.ranges, inputs.abs().amax(dim=0).cpu())
        if self.recorded is not None:
            self.recorded.append(inputs.cpu())
        k, matrix = self.layer.in_rows, self.matrix.to(inputs.device)
        y = inputs @ matrix[:k]
        return y + matrix[k] if self.layer.bias is not None else y

    def fragment_inputs(self, f: Fragment, inputs: torch.Tensor) -> tuple[torch.Tensor, float]:
        """What fragment ``f``'s rows of the crossbar are driven with for these layer inputs (scaled
        into the DAC range, the bias row's constant appended), and the scale ``s`` to undo."""
        k, s_b = self.layer.in_rows, self.bias_scale
        x = inputs[:, f.rows[0] : min(f.rows[1], k)]
        if self.input_scales is not None:
            s = self.input_scales[f.index[0]]
        elif self.exact_inputs:
            s = 1.0
        else:
            s = max(float(x.abs().max()) if x.numel() else 0.0, 1e-30)
        if self.layer.bias is not None and f.rows[1] == k + 1:
            s = max(s, s_b)
            return torch.cat([x / s, x.new_full((x.shape[0], 1), s_b / s)], dim=1), s
        # a contiguous copy made here, on the core's thread
        return (x / s if s != 1.0 else x.contiguous()), s

    def _submit(self, inputs: torch.Tensor) -> list[Future[torch.Tensor]]:
        def job(f):
            def run() -> torch.Tensor:
                x, s = self.fragment_inputs(f, inputs)
                y = self.cores[f.core].matvec(x, rows=f.core_rows, cols=f.core_cols)
                return y if s == 1.0 else y * s

            return run

        return self.executor.submit([(f.core, job(f)) for f in self.plan.fragments])

    def _combine(self, inputs: torch.Tensor, futures: list[Future[torch.Tensor]]) -> torch.Tensor:
        """Sum partial results over row fragments, place them side by side over column fragments
        (on the inputs' device: ``core.matvec`` returns its result there)."""
        y = inputs.new_zeros(inputs.shape[0], self.plan.cols)
        for f, future in zip(self.plan.fragments, futures, strict=True):
            y[:, f.cols[0] : f.cols[1]] += future.result()
        return y

    def extra_repr(self) -> str:
        cores = ",".join(str(c) for c in self.plan.cores)
        return (
            f"{self.layer.op}, {self.plan.rows}×{self.plan.cols}, "
            f"{len(self.plan.fragments)} fragment(s) on core(s) {cores}"
        )
