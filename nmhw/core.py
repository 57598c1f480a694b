"""The ``MVMCore`` contract: one crossbar core of an in-memory-computing chip.

A core holds a ``rows × cols`` array of weights ``W`` (rows are wordlines/inputs, columns are
bitlines/outputs) and computes, over a rectangular region ``R × C`` of it,

    y = x @ W[R, C]        x: (batch, |R|)  →  y: (batch, |C|)

in weight units, whatever the device does underneath (conductances, DAC/ADC, corrections).
Inputs are meant to lie in [-1, 1], the DAC's full scale; cores with finite ``input_bits`` clip
what lies outside, so callers (the deployment stack) scale inputs with a calibrated range.

This module is the interface only: what planners and the deployment stack may call, the data
models that cross it, and the input checks every implementation makes (so all refuse the same
inputs with the same errors). A simulation builds on :class:`nmhw.simulated.SimulatedCore`; a
proxy for a core elsewhere (``remote``) implements ``MVMCore`` directly.
"""

from __future__ import annotations

import abc
import math
import secrets
from collections.abc import Iterable, Mapping
from typing import Any, ClassVar

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, field_validator, model_validator
from typing_extensions import Self

from nmhw.constants import CORE_COLS, CORE_ROWS, DEVICES_PER_CELL, SEED_LIMIT
from nmhw.devices import usable_device
from nmhw.errors import ConfigError, CoreInputError

Region = slice | tuple[int, int] | None
"""A contiguous index range: ``slice(start, stop)``, ``(start, stop)`` or ``None`` (all)."""
OUTPUT_GAIN_RANGE = (1e-6, 1e6)
"""Output gains allowed (``set_output_gain``): calibration picks 0.5 to 16; far beyond, the
converters' steps underflow or overflow float32 and products become NaN."""


MAX_CORE_CELLS = 4096 * 4096
"""The most cells one core may have: 64 times the study's 256 × 256; 65,536 × 65,536 would ask
16 GiB for each of its state tensors before anything says no."""


class CoreConfig(BaseModel):
    """Settings every core has; each backend subclasses it with its own fields (units in names)."""

    model_config = ConfigDict(frozen=True, extra="forbid", allow_inf_nan=False)

    rows: int = Field(CORE_ROWS, ge=1, le=65536, description="wordlines (inputs)")
    cols: int = Field(CORE_COLS, ge=1, le=65536, description="bitlines (outputs)")
    device: str = Field(
        "cpu",
        description="torch device holding the core's state",
        json_schema_extra={"restorable": True},  # names no place to connect nor a file to read
    )

    @field_validator("device")
    @classmethod
    def _a_device_this_machine_has(cls, device: str) -> str:
        return usable_device(device)

    @model_validator(mode="after")
    def _cells_a_simulation_can_hold(self) -> Self:
        if self.rows * self.cols > MAX_CORE_CELLS:
            raise ValueError(
                f"a {self.rows} × {self.cols} core has more than {MAX_CORE_CELLS:,} cells "
                "(4096 × 4096): deploy onto more cores instead"
            )
        return self


class CoreDescription(BaseModel):
    """What a core can do — the only thing planning code may look at (cf. Qiskit's ``Target``).

    The defaults describe an exact core that does not drift, with the study's 4-device cells."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    backend: str = Field(description="the backend that computes (a proxy names the one it reaches)")
    rows: int
    cols: int
    weight_bits: int | None = Field(None, description="weight resolution; None for exact")
    input_bits: int | None = Field(None, description="DAC resolution; None for exact inputs")
    output_bits: int | None = Field(None, description="ADC resolution; None for exact outputs")
    drifts: bool = Field(False, description="whether stored weights change with time")
    devices_per_cell: int = Field(
        DEVICES_PER_CELL, ge=1, description="devices written whenever a cell is programmed"
    )

    @property
    def exact(self) -> bool:
        """Whether products are exact to float precision: no finite weight, input or output bits."""
        return self.weight_bits is None and self.input_bits is None and self.output_bits is None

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
    """One crossbar core, as the deployment stack and planners use it.

    An implementation sets the class attributes ``name`` (the registry key,
    ``nmhw.create_core(name)``) and ``Config`` (its frozen pydantic config, a ``CoreConfig``
    subclass), is built as ``Core(config, seed=seed)`` (``seed``: what its randomness derives
    from, drawn at random if None) and implements the abstract operations.
    A core that holds a connection or other resources releases them in ``close()``; ``with`` a
    core closes it.
    """

    name: ClassVar[str]
    Config: ClassVar[type[CoreConfig]] = CoreConfig

    def __init__(self, config: CoreConfig | None = None, *, seed: int | None = None) -> None:
        config = self.Config() if config is None else config
        if not isinstance(config, self.Config):
            raise TypeError(
                f"{type(self).__name__} needs a {self.Config.__name__}, got {type(config).__name__}"
            )
        self.config = config
        if seed is not None and not is_seed(seed):
            raise ConfigError(f"seed must be an integer in [0, 2**63), got {seed!r}")
        self.seed = secrets.randbits(63) if seed is None else int(seed)

    # ------------------------------------------------------------------ description
    @abc.abstractmethod
    def describe(self) -> CoreDescription:
        """This core's capabilities, for planners that must not depend on the class."""

    @property
    def shape(self) -> tuple[int, int]:
        return (self.config.rows, self.config.cols)

    @property
    @abc.abstractmethod
    def time_s(self) -> float:
        """Simulated seconds since the core was created (programming times are on this clock)."""

    @property
    @abc.abstractmethod
    def stats(self) -> dict[str, float]:
        """Cumulative counters: at least ``mvms`` (one per input vector), ``cells_programmed``
        and ``devices_programmed``; backends add their own (pulses, modelled time and energy)."""

    # ------------------------------------------------------------------ weights and products
    @abc.abstractmethod
    def program(
        self, weights: Any, *, row: int = 0, col: int = 0, only_changed: bool = True
    ) -> ProgramReport:
        """Program a block of weights with its top-left corner at ``(row, col)``.

        With ``only_changed`` (the default, as on the chip's learning step) cells whose target
        equals what they already hold are not touched; a cell never programmed is always
        written. Each written cell counts ``describe().devices_per_cell`` devices."""

    @abc.abstractmethod
    def read(self, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        """The weights of a region as the array holds them now, shape (|rows|, |cols|)."""

    @abc.abstractmethod
    def matvec(self, x: Any, *, rows: Region = None, cols: Region = None) -> torch.Tensor:
        """``x @ W[rows, cols]`` for x of shape (batch, |rows|) or (|rows|,), on x's device."""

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
        cs = check_region(cols, self.config.cols, "cols")
        previous = self.output_gain[cs]
        try:
            out = []
            for gain in gains:
                self.set_output_gain(gain, cols=cs)
                out.append(self.matvec(x, rows=rows, cols=cs))
            return out
        finally:
            self.set_output_gain(previous, cols=cs)

    # ------------------------------------------------------------------ converters and time
    @abc.abstractmethod
    def set_output_gain(self, gain: Any, *, cols: Region = None) -> None:
        """Narrow the output converters' range of these columns by ``gain`` (> 1: finer steps
        that clip sooner; 1: the backend's own range), one value or one per column
        (:func:`check_gain`).

        It is the knob that calibration turns for the most precise products on real data
        (``nmhw.deploy`` measures it); cores with exact outputs (``output_bits`` None) keep it
        without effect. It stays through re-programming and is part of the state."""

    @property
    @abc.abstractmethod
    def output_gain(self) -> torch.Tensor:
        """Each column's output gain (``set_output_gain``), a copy."""

    @abc.abstractmethod
    def drift_correct(self) -> None:
        """Recalibrate the per-column output correction (a no-op where nothing drifts)."""

    @abc.abstractmethod
    def advance_time(self, seconds: float) -> None:
        """Let ``seconds`` of simulated time pass (drift acts on the devices' ages)."""

    # ------------------------------------------------------------------ state and lifetime
    @abc.abstractmethod
    def state_dict(self) -> dict[str, Any]:
        """Everything needed to restore this core exactly, as tensors and plain Python values
        (so it loads with ``torch.load(weights_only=True)``)."""

    @abc.abstractmethod
    def load_state_dict(self, state: Mapping[str, Any]) -> None:
        """Restore a state saved by :meth:`state_dict` of a core with the same backend and
        config; a state that does not fit raises ``StateError`` and changes nothing."""

    def close(self) -> None:  # noqa: B027 (a no-op unless a core holds something: not abstract)
        """Release what the core holds outside this process (nothing, unless it is a proxy)."""

    def __enter__(self) -> Self:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


# ---------------------------------------------------------------------- input checks
def is_seed(value: Any) -> bool:
    """Whether ``value`` is an integer in [0, ``SEED_LIMIT``) (not a bool)."""
    return (
        isinstance(value, (int, np.integer))
        and not isinstance(value, bool)
        and 0 <= value < SEED_LIMIT
    )


def check_region(region: Region, size: int, what: str) -> slice:
    """``region`` of an axis of ``size`` as a slice, or a ``CoreInputError`` that says why not."""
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
            f"{what} {start}:{stop} is outside the core's {size} {what} "
            f"(need 0 <= start < stop <= {size})"
        )
    return slice(int(start), int(stop))


MAX_MAGNITUDE = 1e15
"""The largest weight or input a core takes: a pcm core squares weights for its read noise and
column norms, and 1e20 came back as NaN from every matvec (float32 ends at 3.4e38)."""


def check_tensor(value: Any, what: str, max_magnitude: float = math.inf) -> torch.Tensor:
    """``value`` (a tensor or numpy array of finite real numbers, none of magnitude above
    ``max_magnitude``) as float32, on its device."""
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
    if not value.numel():
        return value
    if value.device.type == "cpu":  # numpy's min and max: a pass each, no temporary array
        a = value.numpy()
        low, high = float(a.min()), float(a.max())  # both NaN if any entry is
    else:
        low, high = (float(v) for v in torch.aminmax(value))
    if not (math.isfinite(low) and math.isfinite(high)):
        raise CoreInputError(
            f"{what} contains NaN or infinite values; clean the data before sending it to a core"
        )
    if max(-low, high) > max_magnitude:
        raise CoreInputError(
            f"{what} has values of magnitude above {max_magnitude:g}, whose squares overflow a "
            "core's float32 arithmetic (read noise, norms); scale the data down"
        )
    return value


def check_batch(x: Any, rows: slice) -> tuple[torch.Tensor, bool]:
    """``x`` checked and as a (batch, |rows|) float32 tensor, and whether it was one vector."""
    xt = check_tensor(x, "x", MAX_MAGNITUDE)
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


def check_matrix(value: Any, what: str) -> torch.Tensor:
    """``value`` checked as a non-empty 2-D float32 matrix, on its device."""
    t = check_tensor(value, what, MAX_MAGNITUDE)
    if t.dim() != 2 or 0 in t.shape:
        raise CoreInputError(
            f"{what} must be a non-empty 2-D matrix (rows, cols), got shape {tuple(t.shape)}"
        )
    return t


def check_gain(gain: Any, cols: slice) -> torch.Tensor:
    """Output gains for ``cols`` (one number in ``OUTPUT_GAIN_RANGE``, or one per column) as a
    float32 vector."""
    if isinstance(gain, (int, float)) and not isinstance(gain, bool):
        gain = torch.tensor(float(gain))
    g = check_tensor(gain, "gain")
    n = cols.stop - cols.start
    if g.dim() == 0:
        g = g.expand(n)
    if tuple(g.shape) != (n,):
        raise CoreInputError(
            f"gain must be one number or {n} of them (one per column {cols.start}:{cols.stop}), "
            f"got shape {tuple(g.shape)}"
        )
    low, high = OUTPUT_GAIN_RANGE
    if not bool(((g >= low) & (g <= high)).all()):
        raise CoreInputError(
            f"gain must be positive, from {low:g} to {high:g} (1 is the backend's own range); "
            f"got values from {float(g.min()):g} to {float(g.max()):g}"
        )
    return g
