"""``SimulatedCore``: the base of the cores simulated in this process (``ideal``, ``pcm``, …).

It does the work every simulation shares — the checks, the targets and which cells hold one,
the "only changed cells are written" rule, output gains, the clock, the seeded generator,
statistics, logging and the saved state — and leaves a backend exactly four underscore
methods: ``_program``, ``_read``, ``_matvec``, ``_drift_correct``. A backend declares its own
frozen config model, the tensors it keeps (``state_tensors``) and, unless it is exact, its
description (``describe``); one whose outputs are digitised also honours ``output_gain``.
"""

from __future__ import annotations

import abc
from collections.abc import Mapping
from typing import Any, ClassVar

import numpy as np
import torch

from nmhw.core import (
    CoreConfig,
    CoreDescription,
    MVMCore,
    ProgramReport,
    Region,
    check_batch,
    check_gain,
    check_matrix,
    check_region,
    is_seed,
)
from nmhw.errors import CoreInputError, StateError
from nmhw.logs import get_logger

log = get_logger(__name__)

STATE_FORMAT = "nmhw.core/1"


class SimulatedCore(MVMCore):
    """A core whose array lives in this process. Subclass it, set ``name``, ``Config``,
    ``state_tensors`` (names of tensor attributes that ``state_dict`` must save) and the four
    ``_`` methods; override ``describe`` (through :meth:`make_description`) unless it is exact."""

    state_tensors: ClassVar[tuple[str, ...]] = ()

    def __init__(self, config: CoreConfig | None = None, *, seed: int | None = None) -> None:
        super().__init__(config, seed=seed)
        self.device = torch.device(self.config.device)
        self.generator = torch.Generator(device=self.device).manual_seed(self.seed)
        self._time_s = 0.0
        self._stats: dict[str, float] = {
            "mvms": 0,
            "matvec_calls": 0,
            "program_calls": 0,
            "cells_programmed": 0,
            "devices_programmed": 0,
            "drift_corrections": 0,
        }
        shape = (self.config.rows, self.config.cols)
        self.target = torch.zeros(shape, dtype=torch.float32, device=self.device)
        self.programmed = torch.zeros(shape, dtype=torch.bool, device=self.device)
        self._output_gain = torch.ones(self.config.cols, dtype=torch.float32, device=self.device)

    # ------------------------------------------------------------------ the four operations
    @abc.abstractmethod
    def _program(
        self, weights: torch.Tensor, rows: slice, cols: slice, mask: torch.Tensor
    ) -> Mapping[str, float] | None:
        """Write ``weights`` (float32, shape of the region) into ``[rows, cols]`` where ``mask``.

        Cells outside ``mask`` keep their state untouched. Return counters to add to the report
        and to ``stats`` (e.g. ``{"pulses": 1234}``), or ``None``.
        """

    @abc.abstractmethod
    def _read(self, rows: slice, cols: slice) -> torch.Tensor:
        """The region's weights as the array holds them now (device state and read noise)."""

    @abc.abstractmethod
    def _matvec(self, x: torch.Tensor, rows: slice, cols: slice) -> torch.Tensor:
        """``x @ W[rows, cols]`` as the hardware computes it; ``x`` is (batch, n_rows) float32."""

    @abc.abstractmethod
    def _drift_correct(self) -> None:
        """Re-estimate the per-column output correction against the current device state."""

    # ------------------------------------------------------------------ description
    def describe(self) -> CoreDescription:
        """An exact core that does not drift; a backend that is not overrides this."""
        return self.make_description()

    def make_description(self, **capabilities: Any) -> CoreDescription:
        """This core's description: its backend and shape, and ``capabilities`` (bits, drift,
        devices per cell) where they differ from ``CoreDescription``'s defaults."""
        return CoreDescription(
            backend=self.name, rows=self.config.rows, cols=self.config.cols, **capabilities
        )

    @property
    def time_s(self) -> float:
        return self._time_s

    @property
    def stats(self) -> dict[str, float]:
        return dict(self._stats)

    # ------------------------------------------------------------------ public operations
    def program(
        self, weights: Any, *, row: int = 0, col: int = 0, only_changed: bool = True
    ) -> ProgramReport:
        w = check_matrix(weights, "weights").to(self.device)
        n_rows, n_cols = w.shape
        rows = check_region((row, row + n_rows), self.config.rows, "rows")
        cols = check_region((col, col + n_cols), self.config.cols, "cols")
        if only_changed:
            mask = ~self.programmed[rows, cols] | (self.target[rows, cols] != w)
        else:
            mask = torch.ones_like(w, dtype=torch.bool)
        counters = dict(self._program(w, rows, cols, mask) or {}) if bool(mask.any()) else {}
        self.target[rows, cols] = torch.where(mask, w, self.target[rows, cols])
        self.programmed[rows, cols] = True
        cells = int(mask.sum())
        report = ProgramReport(
            row=row,
            col=col,
            rows=n_rows,
            cols=n_cols,
            cells_programmed=cells,
            devices_programmed=cells * self.describe().devices_per_cell,
            counters=counters,
        )
        self._count(
            program_calls=1, cells_programmed=cells, devices_programmed=report.devices_programmed
        )
        self._count(**counters)
        log.debug(
            "program", backend=self.name, row=row, col=col, shape=(n_rows, n_cols), cells=cells
        )
        return report

    def read(self, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        rs = check_region(rows, self.config.rows, "rows")
        cs = check_region(cols, self.config.cols, "cols")
        return self._read(rs, cs)

    def matvec(self, x: Any, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        rs = check_region(rows, self.config.rows, "rows")
        cs = check_region(cols, self.config.cols, "cols")
        xt, squeeze = check_batch(x, rs)
        out_device = xt.device
        y = self._matvec(xt.to(self.device), rs, cs)
        self._count(mvms=xt.shape[0], matvec_calls=1)
        y = y.to(out_device)
        return y[0] if squeeze else y

    def set_output_gain(self, gain: Any, *, cols: Region = None) -> None:
        cs = check_region(cols, self.config.cols, "cols")
        self._set_output_gain(check_gain(gain, cs).to(self.device), cs)

    def _set_output_gain(self, gain: torch.Tensor, cols: slice) -> None:
        """Store checked gains; a backend that caches what depends on them extends this."""
        self._output_gain[cols] = gain

    @property
    def output_gain(self) -> torch.Tensor:
        return self._output_gain.clone()

    def drift_correct(self) -> None:
        self._drift_correct()
        self._count(drift_corrections=1)

    def advance_time(self, seconds: float) -> None:
        seconds = float(seconds)
        if not np.isfinite(seconds) or seconds < 0:
            raise CoreInputError(
                f"advance_time needs a finite number of seconds >= 0, got {seconds}"
            )
        if not np.isfinite(self._time_s + seconds):
            raise CoreInputError(
                f"advance_time({seconds:g}) would take the clock past the largest finite time "
                f"(now {self._time_s:g} s); the clock is unchanged"
            )
        self._time_s += seconds

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        """The config, clock, statistics, RNG, targets, output gains and ``state_tensors``."""
        return {
            "format": STATE_FORMAT,
            "backend": self.name,
            "config": self.config.model_dump(mode="json"),
            "seed": self.seed,
            "time_s": self._time_s,
            "stats": dict(self._stats),
            "generator": self.generator.get_state(),
            "target": self.target.cpu().clone(),
            "programmed": self.programmed.cpu().clone(),
            "output_gain": self._output_gain.cpu().clone(),
            "tensors": {n: getattr(self, n).cpu().clone() for n in self.state_tensors},
        }

    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        if not isinstance(state, Mapping) or state.get("format") != STATE_FORMAT:
            raise StateError("not an nmhw core state (missing or unknown 'format')")
        if state.get("backend") != self.name:
            raise StateError(
                f"state belongs to backend {state.get('backend')!r}, this core is {self.name!r}"
            )
        # Everything is read and checked before anything is assigned: a damaged state leaves the
        # core as it was.
        try:
            config = self.Config.model_validate({**state["config"], "device": self.config.device})
            tensors = {n: state["tensors"][n] for n in self.state_tensors}
            target, programmed = state["target"], state["programmed"]
            # (states saved before output gains existed have none: the backend's own range)
            output_gain = state.get("output_gain", torch.ones(self.config.cols))
            seed, time_s, stats = int(state["seed"]), float(state["time_s"]), dict(state["stats"])
            generator = torch.Generator(self.generator.device)
            generator.set_state(state["generator"])
        except (KeyError, TypeError, ValueError, OverflowError, RuntimeError) as exc:
            raise StateError(
                f"damaged {self.name} core state, or one from another nmhw version "
                f"({type(exc).__name__}: {exc})"
            ) from None
        _check_entry_types(state)
        shape = (config.rows, config.cols)
        arrays = (target, programmed)
        if not all(isinstance(t, torch.Tensor) and tuple(t.shape) == shape for t in arrays):
            raise StateError(f"state arrays do not match the configured shape {shape}")
        if config != self.config:
            raise StateError(
                f"state was saved with config {state['config']}, this core has "
                f"{self.config.model_dump(mode='json')}; create the core with the saved config"
            )
        if not (
            isinstance(output_gain, torch.Tensor)
            and output_gain.dtype == torch.float32
            and tuple(output_gain.shape) == (config.cols,)
        ):
            raise StateError(f"state entry 'output_gain' must hold {config.cols} float32 values")
        try:
            check_gain(output_gain, slice(0, config.cols))
        except CoreInputError as exc:
            raise StateError(f"state entry 'output_gain': {exc}") from None
        for n, t in tensors.items():
            current = getattr(self, n)
            if (
                not isinstance(t, torch.Tensor)
                or t.shape != current.shape
                or t.dtype != current.dtype
            ):
                raise StateError(f"state tensor {n!r} has the wrong shape or dtype")
        for n, t in {"target": target, **tensors}.items():
            if t.is_floating_point() and not bool(t.isfinite().all()):
                raise StateError(f"state tensor {n!r} holds NaN or infinite values")
        self._check_state_tensors(tensors, time_s)
        self.seed, self._time_s, self._stats = seed, time_s, stats
        self.generator.set_state(generator.get_state())
        self.target = target.to(self.device).clone()
        self.programmed = programmed.to(self.device).clone()
        for n, t in tensors.items():
            setattr(self, n, t.to(self.device).clone())
        self._output_gain = torch.empty_like(self._output_gain)
        self._set_output_gain(output_gain.to(self.device), slice(0, config.cols))

    def _check_state_tensors(self, tensors: Mapping[str, torch.Tensor], time_s: float) -> None:
        """Refuse (``StateError``) state tensors this backend could never have made, before any
        is loaded: a state file or a network peer may hold anything. Shapes, dtypes and
        finiteness are checked already; a backend with obvious physical bounds checks them."""

    # ------------------------------------------------------------------ helpers
    def _count(self, **increments: float) -> None:
        for key, value in increments.items():
            self._stats[key] = self._stats.get(key, 0) + value

    def __repr__(self) -> str:
        return (
            f"<{type(self).__name__} {self.name!r} {self.config.rows}x{self.config.cols} "
            f"t={self._time_s:g}s>"
        )


_STATE_TENSOR_DTYPES = {"generator": torch.uint8, "target": torch.float32, "programmed": torch.bool}


def _check_entry_types(state: Mapping[str, Any]) -> None:
    """The entries' types, checked before any is used: a state file or a network peer may hold
    anything (``nmhw serve`` loads clients' states)."""
    for key, dtype in _STATE_TENSOR_DTYPES.items():
        t = state.get(key)
        if not isinstance(t, torch.Tensor) or t.dtype != dtype:
            raise StateError(
                f"state entry {key!r} must be a {dtype} tensor of the configured shape"
            )
    stats = state.get("stats")
    if not isinstance(stats, dict) or not all(type(v) in (int, float) for v in stats.values()):
        raise StateError("state entry 'stats' must map counter names to numbers")
    time_s = state.get("time_s")
    if (
        type(state.get("seed")) is not int
        or not is_seed(state["seed"])
        or type(time_s) not in (int, float)
        or not 0 <= time_s < np.inf
    ):
        raise StateError(
            "state entries 'seed' (an int in [0, 2**63)) and 'time_s' (finite, >= 0) are required"
        )
