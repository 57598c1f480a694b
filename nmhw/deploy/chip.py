"""The deployed chip: what L2L code holds once ``deploy`` has run the stack (``pipeline.py``).

    chip = deploy(model, backend="pcm", cores=2, seed=0, calibration=x)
    chip(x); chip.read_weights("head"); chip.program_weights("head", W); chip.stats()
    chip.save("chip.pt"); chip = load_chip("chip.pt", model=model)

A saved chip holds the mapping, every core's ``state_dict()``, each layer's programming targets
and input scales and the host layers' state, written atomically with ``nmhw.io.save_state``;
loading restores the outputs exactly. Where the cores connect (a remote chip's url, its token
file) is the loader's to give again, never the file's (``load_chip``).
"""

from __future__ import annotations

import os
from collections.abc import Callable, Sequence
from typing import Any

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field
from torch import nn

from nmhw.core import MVMCore
from nmhw.deploy.calibration import calibrate_output_gains
from nmhw.deploy.loading import exported_batch, exported_to_bytes
from nmhw.deploy.mapping import Mapping
from nmhw.deploy.progress import OnProgress, ProgressEvent
from nmhw.deploy.runtime import Executor, HardwareMVM, LayerProgramReport
from nmhw.deploy.verification import VerifyReport, verify
from nmhw.errors import ConfigError, CoreInputError, StateError
from nmhw.io import save_state
from nmhw.logs import get_logger
from nmhw.registry import default_registry

log = get_logger(__name__)

STATE_FORMAT = "nmhw.deploy/1"


class DeployedChip:
    """A model whose MVM layers run on cores; everything else runs on the host."""

    def __init__(
        self,
        model: nn.Module,
        layers: Sequence[HardwareMVM],
        cores: Sequence[MVMCore],
        mapping: Mapping,
        executor: Executor,
        *,
        backend: str,
        backend_config: dict[str, Any],
        seed: int | None,
        source: dict[str, str] | None = None,
        exported: torch.export.ExportedProgram | None = None,
    ) -> None:
        self.model = model
        self.cores = list(cores)
        self.mapping = mapping
        self.backend = backend
        self.backend_config = dict(backend_config)
        self.seed = seed
        self.source = dict(source or {})
        self._layers = {m.layer.name: m for m in layers}
        self._executor = executor
        self._exported = exported
        self.static_batch = exported_batch(exported)
        """The batch size an exported program runs at if static (calibration and verification
        then take multiples of it), else None."""

    # ------------------------------------------------------------------ running
    def __call__(self, *args: Any, **kwargs: Any) -> Any:
        return self.model(*args, **kwargs)

    @property
    def layer_names(self) -> list[str]:
        return list(self._layers)

    @property
    def parallel(self) -> bool:
        """Whether fragments on different cores run at the same time (else core after core)."""
        return self._executor.parallel

    @parallel.setter
    def parallel(self, value: bool) -> None:
        self._executor.parallel = bool(value)

    def layer(self, name: str) -> HardwareMVM:
        """The hardware module of a deployed layer."""
        try:
            return self._layers[name]
        except KeyError:
            raise ConfigError(
                f"no deployed layer named {name!r}; deployed layers: {', '.join(self._layers)}"
            ) from None

    # ------------------------------------------------------------------ weights
    def read_weights(self, name: str) -> torch.Tensor:
        """A layer's weights in its software layout, as the cores hold them now."""
        hw = self.layer(name)
        return hw.layer.weight_from_matrix(hw.read_matrix())

    def read_bias(self, name: str) -> torch.Tensor | None:
        """A layer's bias as the cores hold it now (None for a layer without bias)."""
        hw = self.layer(name)
        return None if hw.layer.bias is None else hw.read_matrix()[-1]

    def program_weights(self, name: str, weight: Any, bias: Any = None) -> LayerProgramReport:
        """Re-program one layer (software layout; ``bias`` None keeps it); only changed cells are
        written."""
        hw = self.layer(name)
        w = torch.as_tensor(weight).detach().to(torch.float32).cpu()
        if tuple(w.shape) != tuple(hw.layer.weight.shape):
            raise CoreInputError(
                f"layer {name} needs weights of shape {tuple(hw.layer.weight.shape)}, "
                f"got {tuple(w.shape)}"
            )
        if bias is not None:
            if hw.layer.bias is None:
                raise CoreInputError(f"layer {name} has no bias row to program")
            b = torch.as_tensor(bias).detach().to(torch.float32).cpu()
            if b.shape != (hw.layer.cols,):
                raise CoreInputError(
                    f"layer {name} needs a bias of shape ({hw.layer.cols},), got {tuple(b.shape)}"
                )
        else:  # keep the bias the chip holds now (None: the layer has none)
            b = None if hw.layer.bias is None else hw.matrix[-1]
        matrix = hw.layer.matrix(w, b)
        if not bool(torch.isfinite(matrix).all()):
            raise CoreInputError(f"weights for layer {name} contain NaN or infinite values")
        hw.matrix = matrix
        report = hw.program()
        log.info("program_layer", layer=name, cells=report.cells_programmed)
        return report

    def program(
        self, *, only_changed: bool = True, on_progress: OnProgress | None = None
    ) -> list[LayerProgramReport]:
        """Program every layer's fragments; ``on_progress`` hears of the cells as they are."""
        total, done = self.mapping.cells_total, 0

        def report(layer: str | None = None, finished: bool = False) -> None:
            if on_progress is not None:
                on_progress(ProgressEvent("program", done, total, "cells", layer, finished))

        def fragment(cells: int, layer: str) -> None:
            nonlocal done
            done += cells
            report(layer)

        report()
        reports = []
        for name, hw in self._layers.items():
            report(name)
            reports.append(
                hw.program(
                    only_changed=only_changed, on_fragment=lambda n, name=name: fragment(n, name)
                )
            )
        report(finished=True)
        return reports

    def calibrate_output_gains(
        self,
        batch: torch.Tensor,
        *,
        on_progress: OnProgress | None = None,
        recorded: bool = False,
    ) -> dict[str, list[float]]:
        """Measure every fragment's output gain on ``batch`` (model inputs) and set it on its
        core (``calibration.calibrate_output_gains``); the gains, per layer. ``deploy`` does this
        when given a calibration batch; call it again after the weights changed a lot.
        ``recorded``: the layers' inputs for this batch were recorded by the input calibration
        just before (``deploy``'s single pass), so the batch is not run again."""
        gains = calibrate_output_gains(
            self.model,
            list(self._layers.values()),
            torch.as_tensor(batch, dtype=torch.float32),
            recorded=recorded,
            static_batch=self.static_batch,
            on_progress=on_progress,
        )
        log.info("output_gains_calibrated", gains=gains)
        return gains

    # ------------------------------------------------------------------ the cores
    def stats(self) -> dict[str, float]:
        """Core counters summed over the cores (mvms, cells_programmed, devices_programmed, …)."""
        total: dict[str, float] = {}
        for core in self.cores:
            for key, value in core.stats.items():
                total[key] = total.get(key, 0) + value
        return total

    def advance_time(self, seconds: float) -> None:
        for core in self.cores:
            core.advance_time(seconds)

    def drift_correct(self) -> None:
        for core in self.cores:
            core.drift_correct()

    @property
    def time_s(self) -> float:
        """The chip's clock: the latest of its cores' (they advance together)."""
        return max(core.time_s for core in self.cores)

    @property
    def drifts(self) -> bool:
        """Whether any core's stored weights change with time."""
        return any(core.describe().drifts for core in self.cores)

    def age(self, seconds: float, *, correct: bool = True) -> AgeReport:
        """Let the chip sit for ``seconds`` after programming, then drift-correct it if asked.

        Nothing happens at 0 s (nothing has drifted, so the chip stays exactly as deployed), and
        a chip that does not drift is not corrected: its outputs stay the same at any age."""
        seconds = float(seconds)
        if not np.isfinite(seconds) or seconds < 0:
            raise ConfigError(
                f"the chip's age must be a finite number of seconds >= 0, got {seconds}"
            )
        self.advance_time(seconds)
        corrected = bool(correct and seconds > 0 and self.drifts)
        if corrected:
            self.drift_correct()
        report = AgeReport(
            drift_s=float(seconds),
            drift_corrected=corrected,
            chip_time_s=self.time_s,
            backend_drifts=self.drifts,
        )
        log.info("chip_aged", **report.model_dump())
        return report

    def verify(
        self, reference: Callable[[torch.Tensor], torch.Tensor], batch: torch.Tensor
    ) -> VerifyReport:
        """Hardware against software outputs on ``batch``, at the output and per layer."""
        return verify(self.model, self._layers, reference, batch, self.static_batch)

    def close(self) -> None:
        """Stop the worker threads and close the cores that hold a connection (remote ones)."""
        self._executor.close()
        close_cores(self.cores)

    # ------------------------------------------------------------------ state
    def state_dict(self) -> dict[str, Any]:
        archive = None
        if self._exported is not None:
            archive = torch.frombuffer(
                bytearray(exported_to_bytes(self._exported)), dtype=torch.uint8
            )
        return {
            "format": STATE_FORMAT,
            "backend": self.backend,
            **_saved_options(self.backend, self.backend_config),
            "seed": self.seed,
            "source": self.source,
            "mapping": self.mapping.model_dump(mode="json"),
            "cores": [core.state_dict() for core in self.cores],
            "layers": {
                name: {
                    "matrix": hw.matrix.clone(),
                    "input_scales": None
                    if hw.input_scales is None
                    else {str(k): v for k, v in hw.input_scales.items()},
                }
                for name, hw in self._layers.items()
            },
            "host_state": self.model.state_dict(),
            "export_archive": archive,
        }

    def save(self, path: str | os.PathLike[str]) -> None:
        """Write the programmed chip atomically (the old file or the new one, never half); a
        path the system refuses is one line (it may pass ``check_writable``: ``/proc/…``)."""
        try:
            save_state(self.state_dict(), path)
        except OSError as exc:
            raise StateError(
                f"cannot write {path} ({exc.strerror or exc}); save the chip elsewhere"
            ) from None

    def __repr__(self) -> str:
        return f"<DeployedChip {self.backend!r} {len(self.cores)} cores, layers {self.layer_names}>"


class AgeReport(BaseModel):
    """What :meth:`DeployedChip.age` did."""

    model_config = ConfigDict(frozen=True)

    drift_s: float = Field(description="seconds the chip sat after programming")
    drift_corrected: bool = Field(description="whether drift_correct() ran afterwards")
    chip_time_s: float = Field(description="the chip's clock once aged")
    backend_drifts: bool = Field(
        description="False: the backend does not drift, so the age changes nothing"
    )

    def describe(self) -> str:
        """One line for a human: the age, and whether it was corrected or changes nothing."""
        if not self.backend_drifts:
            what = "the backend does not drift, so the age changes nothing"
        elif self.drift_s == 0:
            what = "fresh, as deployed"
        else:
            what = "drift-corrected" if self.drift_corrected else "not drift-corrected"
        return f"aged {self.drift_s:g} s after programming ({what}); clock {self.chip_time_s:g} s"


def close_cores(cores: Sequence[MVMCore]) -> None:
    """Close every core (a remote core's connection; others hold nothing)."""
    for core in cores:
        core.close()


def _saved_options(backend: str, options: dict[str, Any]) -> dict[str, Any]:
    """The backend options a chip file keeps: those a file may restore, and only the names of
    the rest (a url, a token file, a token itself), which whoever loads it must give again."""
    restorable = default_registry().get(backend).restorable_options()
    return {
        "backend_config": {k: v for k, v in options.items() if k in restorable},
        "backend_options_not_saved": sorted(k for k in options if k not in restorable),
    }
