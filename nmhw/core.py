"""The ``MVMCore`` contract: one crossbar core of an in-memory-computing chip.

A core holds a ``rows × cols`` array of weights ``W`` (rows are wordlines/inputs, columns are
bitlines/outputs) and computes, over a rectangular region ``R × C`` of it,

    y = x @ W[R, C]        x: (batch, |R|)  →  y: (batch, |C|)

in weight units, whatever the device does underneath (conductances, DAC/ADC, corrections).
Inputs are meant to lie in [-1, 1], the DAC's full scale; cores with finite ``input_bits`` clip
what lies outside, so callers (the deployment stack) scale inputs with a calibrated range.

Public methods live here and do the shared work (validation, stats, logging, the clock, state);
a backend implements exactly four underscore methods — ``_program``, ``_read``, ``_matvec``,
``_drift_correct`` — and declares its own frozen config model and the tensors it keeps (one
whose outputs are digitised also honours ``output_gain``, see ``set_output_gain``).
"""

from __future__ import annotations

import abc
import secrets
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field

from nmhw.constants import CORE_COLS, CORE_ROWS, DEVICES_PER_CELL
from nmhw.errors import CoreInputError, StateError
from nmhw.logs import get_logger

log = get_logger(__name__)

Region = slice | tuple[int, int] | None
"""A contiguous index range: ``slice(start, stop)``, ``(start, stop)`` or ``None`` (all)."""

STATE_FORMAT = "nmhw.core/1"


class CoreConfig(BaseModel):
    """Settings every core has; each backend subclasses this with its own fields (units in names)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    rows: int = Field(CORE_ROWS, ge=1, le=65536, description="wordlines (inputs)")
    cols: int = Field(CORE_COLS, ge=1, le=65536, description="bitlines (outputs)")
    device: str = Field("cpu", description="torch device holding the core's state")


class CoreDescription(BaseModel):
    """What a core can do — the only thing planning code may look at (cf. Qiskit's ``Target``)."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    backend: str = Field(description="the backend that computes (a proxy names the one it reaches)")
    rows: int
    cols: int
    weight_bits: int | None = Field(description="weight resolution; None for exact")
    input_bits: int | None = Field(description="DAC resolution; None for exact inputs")
    output_bits: int | None = Field(description="ADC resolution; None for exact outputs")
    drifts: bool = Field(description="whether stored weights change with time")
    devices_per_cell: int = DEVICES_PER_CELL

    @property
    def cells(self) -> int:
        return self.rows * self.cols

    @property
    def devices(self) -> int:
        return self.cells * self.devices_per_cell


class ProgramReport(BaseModel):
    """What one ``program`` call did."""

    model_config = ConfigDict(frozen=True)

    row: int
    col: int
    rows: int
    cols: int
    cells_programmed: int = Field(description="cells whose target changed and were written")
    devices_programmed: int = Field(description="cells_programmed × devices per cell")
    counters: dict[str, float] = Field(
        default_factory=dict, description="backend counters, e.g. pulses, modelled time/energy"
    )


class MVMCore(abc.ABC):
    """One crossbar core. Subclass it, set ``name``, ``Config`` and the four ``_`` methods.

    Class attributes a backend sets:
      * ``name`` — the registry key (``nmhw.create_core(name)``);
      * ``Config`` — its frozen pydantic config (a ``CoreConfig`` subclass);
      * ``state_tensors`` — names of tensor attributes that ``state_dict`` must save;
      * ``weight_bits``, ``input_bits``, ``output_bits``, ``drifts`` — for ``describe()``
        (instance attributes may override them when they depend on the config).
    """

    name: ClassVar[str]
    Config: ClassVar[type[CoreConfig]] = CoreConfig
    state_tensors: ClassVar[tuple[str, ...]] = ()
    weight_bits: int | None = None
    input_bits: int | None = None
    output_bits: int | None = None
    drifts: bool = False

    def __init__(self, config: CoreConfig | None = None, *, seed: int | None = None) -> None:
        config = self.Config() if config is None else config
        if not isinstance(config, self.Config):
            raise TypeError(
                f"{type(self).__name__} needs a {self.Config.__name__}, got {type(config).__name__}"
            )
        self.config = config
        self.device = torch.device(config.device)
        self.seed = secrets.randbits(63) if seed is None else int(seed)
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
        shape = (config.rows, config.cols)
        self.target = torch.zeros(shape, dtype=torch.float32, device=self.device)
        self.programmed = torch.zeros(shape, dtype=torch.bool, device=self.device)
        self._output_gain = torch.ones(config.cols, dtype=torch.float32, device=self.device)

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

    # ------------------------------------------------------------------ public API
    def describe(self) -> CoreDescription:
        """This core's capabilities, for planners that must not depend on the class."""
        return CoreDescription(
            backend=self.name,
            rows=self.config.rows,
            cols=self.config.cols,
            weight_bits=self.weight_bits,
            input_bits=self.input_bits,
            output_bits=self.output_bits,
            drifts=self.drifts,
        )

    @property
    def shape(self) -> tuple[int, int]:
        return (self.config.rows, self.config.cols)

    @property
    def time_s(self) -> float:
        """Simulated seconds since the core was created (programming times are on this clock)."""
        return self._time_s

    @property
    def stats(self) -> dict[str, float]:
        """Cumulative counters: at least ``mvms`` (one per input vector), ``cells_programmed``
        and ``devices_programmed``; backends add their own (pulses, modelled time and energy)."""
        return dict(self._stats)

    def program(
        self, weights: Any, *, row: int = 0, col: int = 0, only_changed: bool = True
    ) -> ProgramReport:
        """Program a block of weights with its top-left corner at ``(row, col)``.

        With ``only_changed`` (the default, as on the chip's learning step) cells whose target
        equals what they already hold are not touched; a cell never programmed is always written.
        """
        w = self._as_matrix(weights, "weights")
        n_rows, n_cols = w.shape
        rows = self._region((row, row + n_rows), self.config.rows, "rows")
        cols = self._region((col, col + n_cols), self.config.cols, "cols")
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
            devices_programmed=cells * DEVICES_PER_CELL,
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
        """The weights of a region as the array holds them now, shape (|rows|, |cols|)."""
        rs = self._region(rows, self.config.rows, "rows")
        cs = self._region(cols, self.config.cols, "cols")
        return self._read(rs, cs)

    def matvec(self, x: Any, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        """``x @ W[rows, cols]`` for x of shape (batch, |rows|) or (|rows|,)."""
        rs = self._region(rows, self.config.rows, "rows")
        cs = self._region(cols, self.config.cols, "cols")
        xt, squeeze = self._as_batch(x, rs)
        out_device = xt.device
        y = self._matvec(xt.to(self.device), rs, cs)
        self._count(mvms=xt.shape[0], matvec_calls=1)
        y = y.to(out_device)
        return y[0] if squeeze else y

    def matvec_many(
        self, xs: Iterable[Any], *, rows: Region = None, cols: Region = None
    ) -> list[torch.Tensor]:
        """``[matvec(x) for x in xs]`` over one region: independent batches, results in order.

        The same results as calling ``matvec`` in a loop; a backend with latency to hide (a core
        across the network) overrides it to keep several batches in flight at once."""
        return [self.matvec(x, rows=rows, cols=cols) for x in xs]

    def matvec_at_gains(
        self, x: Any, gains: Iterable[float], *, rows: Region = None, cols: Region = None
    ) -> list[torch.Tensor]:
        """``matvec(x)`` with these columns' output gain set to each of ``gains`` in turn, one
        result per gain; the columns keep their own gains. It is what output calibration
        measures. This default sets each gain and runs ``matvec``; a backend whose converters
        follow an analog product (``pcm``) overrides it to compute that product once."""
        cs = self._region(cols, self.config.cols, "cols")
        previous = self.output_gain[cs]
        try:
            out = []
            for gain in gains:
                self.set_output_gain(gain, cols=cs)
                out.append(self.matvec(x, rows=rows, cols=cs))
            return out
        finally:
            self.set_output_gain(previous, cols=cs)

    def set_output_gain(self, gain: Any, *, cols: Region = None) -> None:
        """Narrow the output converters' range of these columns by ``gain`` (> 1: finer steps
        that clip sooner; 1: the backend's own range), one value or one per column.

        It is the knob that calibration turns for the most precise products on real data
        (``nmhw.deploy`` measures it); cores with exact outputs (``output_bits`` None) keep it
        without effect. It stays through re-programming and is part of the state."""
        cs = self._region(cols, self.config.cols, "cols")
        if isinstance(gain, (int, float)) and not isinstance(gain, bool):
            gain = torch.tensor(float(gain))
        g = self._as_tensor(gain, "gain")
        n = cs.stop - cs.start
        if g.dim() == 0:
            g = g.expand(n)
        if tuple(g.shape) != (n,):
            raise CoreInputError(
                f"gain must be one number or {n} of them (one per column {cs.start}:{cs.stop}), "
                f"got shape {tuple(g.shape)}"
            )
        if not bool((g > 0).all()):
            raise CoreInputError(
                "gain must be positive (1 is the backend's own range); got values <= 0"
            )
        self._set_output_gain(g.to(self.device), cs)

    def _set_output_gain(self, gain: torch.Tensor, cols: slice) -> None:
        """Store checked gains; a backend that caches what depends on them extends this."""
        self._output_gain[cols] = gain

    @property
    def output_gain(self) -> torch.Tensor:
        """Each column's output gain (``set_output_gain``), a copy."""
        return self._output_gain.clone()

    def drift_correct(self) -> None:
        """Recalibrate the per-column output correction (a no-op where nothing drifts)."""
        self._drift_correct()
        self._count(drift_corrections=1)

    def advance_time(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass (drift acts on the devices' ages)."""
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
        """Everything needed to restore this core exactly: config, clock, RNG, device state.

        Holds only tensors and plain Python values, so it loads with ``torch.load(weights_only=True)``.
        """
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
        """Restore a state saved by :meth:`state_dict` of a core with the same backend and shape."""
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
        except (KeyError, TypeError, ValueError, RuntimeError) as exc:
            raise StateError(
                f"damaged {self.name} core state, or one from another nmhw version "
                f"({type(exc).__name__}: {exc})"
            ) from None
        if not (np.isfinite(time_s) and time_s >= 0):
            raise StateError(f"state entry 'time_s' must be finite and >= 0, got {time_s}")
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
            and bool(((output_gain > 0) & output_gain.isfinite()).all())
        ):
            raise StateError(
                f"state entry 'output_gain' must hold {config.cols} finite positive float32 values"
            )
        for n, t in tensors.items():
            current = getattr(self, n)
            if (
                not isinstance(t, torch.Tensor)
                or t.shape != current.shape
                or t.dtype != current.dtype
            ):
                raise StateError(f"state tensor {n!r} has the wrong shape or dtype")
        self.seed, self._time_s, self._stats = seed, time_s, stats
        self.generator.set_state(generator.get_state())
        self.target = target.to(self.device).clone()
        self.programmed = programmed.to(self.device).clone()
        for n, t in tensors.items():
            setattr(self, n, t.to(self.device).clone())
        self._output_gain = torch.empty_like(self._output_gain)
        self._set_output_gain(output_gain.to(self.device), slice(0, config.cols))

    # ------------------------------------------------------------------ helpers
    def _count(self, **increments: float) -> None:
        for key, value in increments.items():
            self._stats[key] = self._stats.get(key, 0) + value

    @staticmethod
    def _region(region: Region, size: int, what: str) -> slice:
        if region is None:
            return slice(0, size)
        if isinstance(region, slice):
            if region.step not in (None, 1):
                raise CoreInputError(f"{what} must be contiguous (step 1), got {region}")
            start, stop = region.start or 0, size if region.stop is None else region.stop
        elif isinstance(region, tuple) and len(region) == 2:
            start, stop = region
        else:
            raise CoreInputError(
                f"{what} must be None, a slice or a (start, stop) pair, got {region!r}"
            )
        if not all(isinstance(v, (int, np.integer)) for v in (start, stop)):
            raise CoreInputError(f"{what} bounds must be integers, got {region!r}")
        if not 0 <= start < stop <= size:
            raise CoreInputError(
                f"{what} {start}:{stop} is outside the core's {size} {what} (need 0 <= start < stop <= {size})"
            )
        return slice(int(start), int(stop))

    @staticmethod
    def _as_tensor(value: Any, what: str) -> torch.Tensor:
        if isinstance(value, np.ndarray):
            value = torch.from_numpy(value)
        if not isinstance(value, torch.Tensor):
            raise CoreInputError(
                f"{what} must be a torch.Tensor or numpy array, got {type(value).__name__}"
            )
        if (
            value.dtype == torch.bool
            or value.is_complex()
            or not (
                value.is_floating_point()
                or value.dtype in (torch.int8, torch.int16, torch.int32, torch.int64, torch.uint8)
            )
        ):
            raise CoreInputError(f"{what} must hold real numbers, got dtype {value.dtype}")
        value = value.detach().to(torch.float32)
        finite = (
            bool(np.isfinite(value.numpy()).all())  # several times cheaper than torch on CPU
            if value.device.type == "cpu"
            else bool(torch.isfinite(value).all())
        )
        if not finite:
            raise CoreInputError(
                f"{what} contains NaN or infinite values; clean the data before sending it to a core"
            )
        return value

    def _as_batch(self, x: Any, rows: slice) -> tuple[torch.Tensor, bool]:
        """``x`` checked and as a (batch, |rows|) float32 tensor, and whether it was one vector."""
        xt = self._as_tensor(x, "x")
        squeeze = xt.dim() == 1
        if squeeze:
            xt = xt.unsqueeze(0)
        n_rows = rows.stop - rows.start
        if xt.dim() != 2 or xt.shape[1] != n_rows:
            raise CoreInputError(
                f"x must have shape (batch, {n_rows}) for rows {rows.start}:{rows.stop}, "
                f"got {tuple(xt.shape)}"
            )
        return xt, squeeze

    def _as_matrix(self, value: Any, what: str) -> torch.Tensor:
        t = self._as_tensor(value, what)
        if t.dim() != 2 or 0 in t.shape:
            raise CoreInputError(
                f"{what} must be a non-empty 2-D matrix (rows, cols), got shape {tuple(t.shape)}"
            )
        return t.to(self.device)

    def __repr__(self) -> str:
        return f"<{type(self).__name__} {self.name!r} {self.config.rows}x{self.config.cols} t={self._time_s:g}s>"
