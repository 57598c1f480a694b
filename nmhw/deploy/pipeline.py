"""``deploy`` and ``load_chip``: the stack run in order, from a model to a programmed chip.

The cores are created, then the model is parsed into its MVM layers (``parsing.py``), the layers
are planned onto the cores (``mapping.py``), a hardware module is built for each layer with its
plan (``runtime.py``) and the model is rewritten to call them (``rewriting.py``). ``deploy``
then calibrates and programs the chip; ``load_chip`` restores what a saved one holds.
"""

from __future__ import annotations

import os
from collections.abc import Sequence
from typing import Any

import numpy as np
import torch
from torch import nn

from nmhw.constants import DEFAULT_CORES
from nmhw.core import MVMCore, is_seed
from nmhw.deploy.calibration import calibrate
from nmhw.deploy.chip import STATE_FORMAT, DeployedChip, close_cores
from nmhw.deploy.loading import build_from_factory, exported_from_bytes
from nmhw.deploy.mapping import Mapping, plan_mapping
from nmhw.deploy.parsing import parse
from nmhw.deploy.progress import OnProgress
from nmhw.deploy.rewriting import rewrite
from nmhw.deploy.runtime import Executor, HardwareMVM
from nmhw.errors import ConfigError, StateError
from nmhw.io import load_state
from nmhw.logs import get_logger
from nmhw.registry import create_core, default_registry

log = get_logger(__name__)

ModelLike = nn.Module | torch.export.ExportedProgram


def _check_cores(n_cores: int) -> None:
    if not isinstance(n_cores, int) or n_cores < 1:
        raise ConfigError(f"cores must be a positive integer, got {n_cores!r}")


def core_seeds(seed: int | None, n: int) -> list[int | None]:
    """Independent seeds for ``n`` cores derived from one (None: every core random)."""
    _check_cores(n)
    if seed is None:
        return [None] * n
    if not is_seed(seed):
        raise ConfigError(f"seed must be None or an integer from 0 to 2**63 - 1, got {seed}")
    children = np.random.SeedSequence(int(seed)).spawn(n)
    return [int(c.generate_state(1, dtype=np.uint64)[0] >> np.uint64(1)) for c in children]


def _assemble(
    model: ModelLike,
    backend: str,
    n_cores: int,
    seeds: Sequence[int | None],
    backend_config: dict[str, Any],
    parallel: bool,
) -> tuple[nn.Module, list[HardwareMVM], list[MVMCore], Mapping, Executor]:
    """The cores, then parse → plan → build → rewrite: the deployed model, its hardware modules,
    the cores, the mapping and the executor (the cores closed again if a step fails)."""
    _check_cores(n_cores)
    cores: list[MVMCore] = []
    executor = Executor(n_cores, parallel)
    try:
        cores.extend(create_core(backend, seed=s, **backend_config) for s in seeds)
        parsed = parse(model)
        mapping = plan_mapping(
            [(layer.name, layer.rows, layer.cols) for layer in parsed.layers],
            [c.describe() for c in cores],
        )
        built = [
            HardwareMVM(layer, plan, cores, executor)
            for layer, plan in zip(parsed.layers, mapping.layers, strict=True)
        ]
        hw_model = rewrite(parsed, built)
    except BaseException:
        close_cores(cores)
        raise
    return hw_model, built, cores, mapping, executor


def deploy(
    model: ModelLike,
    backend: str = "ideal",
    cores: int = DEFAULT_CORES,
    seed: int | None = 0,
    calibration: torch.Tensor | None = None,
    backend_config: dict[str, Any] | None = None,
    *,
    on_progress: OnProgress | None = None,
    calibrate_outputs: bool = True,
    parallel: bool = True,
    source: dict[str, str] | None = None,
) -> DeployedChip:
    """Map, calibrate and program ``model`` onto ``cores`` new cores of ``backend``.

    ``calibration`` is a batch of model inputs for the input ranges (None: dynamic ranges) and,
    with ``calibrate_outputs``, the output gains measured once programmed (``calibration.py``);
    ``backend_config`` goes to ``nmhw.create_core``; core *i* is seeded from ``seed``;
    ``on_progress`` hears of the programming and the output gains' measurement (``progress.py``).
    """
    backend_config = dict(backend_config or {})
    hw_model, layers, core_list, mapping, executor = _assemble(
        model, backend, cores, core_seeds(seed, cores), backend_config, parallel
    )
    exported = model if isinstance(model, torch.export.ExportedProgram) else None
    chip = DeployedChip(
        hw_model,
        layers,
        core_list,
        mapping,
        executor,
        backend=backend,
        backend_config=backend_config,
        seed=seed,
        source=source,
        exported=exported,
    )
    try:
        batch = None if calibration is None else torch.as_tensor(calibration, dtype=torch.float32)
        if batch is not None:  # the output gains' inputs are recorded in the same pass
            calibrate(
                hw_model, layers, batch, record=calibrate_outputs, static_batch=chip.static_batch
            )
        reports = chip.program(on_progress=on_progress)
        if batch is not None and calibrate_outputs:
            chip.calibrate_output_gains(batch, on_progress=on_progress, recorded=True)
    except BaseException:
        chip.close()
        raise
    log.info(
        "deployed",
        backend=backend,
        cores=cores,
        layers=len(layers),
        cells=sum(r.cells_programmed for r in reports),
        devices=mapping.devices_total,
    )
    return chip


def _restored_config(
    path: str | os.PathLike[str], state: dict[str, Any], given: dict[str, Any]
) -> dict[str, Any]:
    """The saved backend's options to create the cores with: the file's numbers, booleans and
    fixed choices (``BackendInfo.restorable_options``), then the caller's ``given``. A file
    never chooses where its cores connect or which local file they read: an option of any other
    kind (a remote core's ``url`` or ``token_file``; files since saving keep only its name) must
    be given again."""
    saved, unsaved = state.get("backend_config"), state.get("backend_options_not_saved", [])
    if (
        not isinstance(state.get("backend"), str)
        or not isinstance(saved, dict)
        or not (isinstance(unsaved, list) and all(isinstance(k, str) for k in unsaved))
    ):
        raise StateError(f"{path}: corrupt deployed-chip file (no backend or backend_config)")
    restorable = default_registry().get(state["backend"]).restorable_options()
    missing = sorted((set(saved) - restorable | set(unsaved)) - set(given))
    if missing:
        fields = ", ".join(f"{k!r}: ..." for k in missing)
        raise StateError(
            f"{path}: the chip was saved with {state['backend']!r} options that a file may not "
            f"choose ({', '.join(missing)}: they could connect elsewhere, read a local file or "
            f"hold a secret); pass your own: load_chip(path, ..., backend_config={{{fields}}})"
        )
    return {**{k: v for k, v in saved.items() if k in restorable}, **given}


def load_chip(
    path: str | os.PathLike[str],
    model: ModelLike | str | None = None,
    *,
    backend_config: dict[str, Any] | None = None,
) -> DeployedChip:
    """Restore a chip saved with :meth:`DeployedChip.save`.

    ``model`` gives the architecture (the software model, or a ``package.module:factory``);
    it may be left out when the chip was deployed from a ``torch.export`` program.
    ``backend_config`` gives the backend options the file may not set (a remote chip's ``url``
    and ``token_file``, say) and overrides saved ones; the file restores only options that are
    numbers, booleans or fixed choices, so a chip file cannot make loading connect somewhere.
    """
    state = load_state(path)
    if not isinstance(state, dict) or state.get("format") != STATE_FORMAT:
        raise StateError(f"{path}: not a deployed-chip file (missing or unknown 'format')")
    config = _restored_config(path, state, dict(backend_config or {}))
    cores: list[MVMCore] = []
    try:
        if model is None:
            if state["export_archive"] is None:
                origin = state["source"].get("factory") or "a Python model"
                raise StateError(
                    f"{path}: the chip was deployed from {origin}; "
                    "pass the model (load_chip(path, model=...))"
                )
            model = exported_from_bytes(
                state["export_archive"].numpy().tobytes(), f"{path} (export archive)"
            )
        elif isinstance(model, str):
            model = build_from_factory(model)
        saved = Mapping.model_validate(state["mapping"])
        seeds = [c["seed"] for c in state["cores"]]
        hw_model, layers, cores, mapping, executor = _assemble(
            model, state["backend"], len(saved.cores), seeds, config, True
        )
        if mapping != saved:
            raise StateError(
                f"{path}: the model's layers do not match the saved mapping; "
                "pass the model it was deployed from"
            )
        for core, core_state in zip(cores, state["cores"], strict=True):
            core.load_state_dict(core_state)
        hw_model.load_state_dict(state["host_state"], strict=True)
        for hw in layers:
            saved_layer = state["layers"][hw.layer.name]
            hw.matrix = saved_layer["matrix"].clone()
            scales = saved_layer["input_scales"]
            hw.input_scales = (
                None if scales is None else {int(k): float(v) for k, v in scales.items()}
            )
    except BaseException as exc:
        close_cores(cores)
        if isinstance(exc, ConfigError):  # a saved option this machine cannot honour
            raise StateError(
                f"{path}: the backend options (the file's, with yours applied) do not work here "
                f"({exc}); override them: load_chip(path, ..., backend_config={{'device': 'cpu'}}, "
                "say)"
            ) from None
        if isinstance(exc, (KeyError, TypeError, ValueError, RuntimeError)):
            raise StateError(
                f"{path}: corrupt deployed-chip file ({type(exc).__name__}: {str(exc)[:200]})"
            ) from None
        raise
    return DeployedChip(
        hw_model,
        layers,
        cores,
        mapping,
        executor,
        backend=state["backend"],
        backend_config=config,
        seed=state["seed"],
        source=state["source"],
        exported=model if isinstance(model, torch.export.ExportedProgram) else None,
    )
