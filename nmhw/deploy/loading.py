"""Loading models safely: nothing in a model file gets to run code unless the user says so.

Three kinds of file are understood:

* a ``torch.export`` archive (``torch.export.save``): a graph plus tensors. ``torch.export.load``
  itself falls back to unpickling for some payloads, so the archive is inspected first and
  refused if any payload is pickled (custom objects, pickled tensors, compiled code);
* a ``state_dict`` saved with ``torch.save``: tensors only, read with ``weights_only=True``; the
  architecture comes from a factory named as ``package.module:factory`` (``factory``);
* a pickled full module (``torch.save(model)``): unpickling runs arbitrary code, so it is
  loaded only with ``trust_pickle=True``, and the error says so.

Anything else — empty, truncated, or of an unknown kind — is a one-line :class:`ModelLoadError`.
"""

from __future__ import annotations

import contextlib
import importlib
import io
import json
import os
import sys
import warnings
import zipfile
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import torch
from torch import nn

from nmhw.deploy.errors import ModelLoadError
from nmhw.errors import ConfigError

PICKLE_HINT = (
    "pickles run arbitrary code when loaded: pass trust_pickle=True only for a file you trust, "
    "or re-save the model with torch.export.save or as a state_dict"
)
TRUST_PICKLE = ("trust_pickle", True)
"""The argument that loads a pickle anyway (``DeployError.fix``)."""
FACTORY = ("factory", "package.module:factory")
"""The argument that names a model's architecture (``DeployError.fix``)."""
KINDS = (
    "a torch.export archive (torch.export.save), a state_dict saved with torch.save, "
    "or a pickled module"
)


@dataclass(frozen=True)
class LoadedModel:
    """A model ready to deploy and where it came from."""

    model: nn.Module | torch.export.ExportedProgram
    kind: str  # "export" | "state_dict" | "pickle" | "factory"
    source: dict[str, str] = field(default_factory=dict)

    @property
    def example_input(self) -> torch.Tensor | None:
        """The first example input of an exported program (its shape is the one it was exported
        at)."""
        if isinstance(self.model, torch.export.ExportedProgram) and self.model.example_inputs:
            args = self.model.example_inputs[0]
            if args and isinstance(args[0], torch.Tensor):
                return args[0]
        return None


def exported_batch(model: Any) -> int | None:
    """The batch size a ``torch.export`` program was exported at if it is static (it then runs
    on batches of exactly that size), else None (a dynamic batch, or not an exported program)."""
    if not isinstance(model, torch.export.ExportedProgram):
        return None
    user_inputs = set(model.graph_signature.user_inputs)
    for node in model.graph.nodes:
        if node.op == "placeholder" and node.name in user_inputs:
            value = node.meta.get("val")
            dims = getattr(value, "shape", None)
            return dims[0] if dims and type(dims[0]) is int else None
    return None


def batch_slices(batch: torch.Tensor, static: int | None) -> tuple[torch.Tensor, ...]:
    """``batch`` as the pieces a model of ``static`` batch size (None: any) runs on."""
    if static is None:
        return (batch,)
    if batch.shape[0] % static:
        raise ConfigError(
            f"the exported program runs on batches of exactly {static} inputs (a static batch "
            f"size), so it takes multiples of {static}, not {batch.shape[0]}; or export it with "
            "dynamic_shapes"
        )
    return batch.split(static)


@contextlib.contextmanager
def _importable_from_cwd() -> Iterator[None]:
    """Modules in the working directory importable while loading, as under ``python -m``; an
    installed ``nmhw`` script has only its own directory on ``sys.path``."""
    cwd = os.getcwd()
    added = cwd not in sys.path and "" not in sys.path
    if added:
        sys.path.insert(0, cwd)
    try:
        yield
    finally:
        if added:
            sys.path.remove(cwd)


def import_factory(spec: str) -> Callable[[], nn.Module]:
    """The callable named by ``package.module:factory`` (also looked for in the working
    directory)."""
    module_name, sep, attr = spec.partition(":")
    if not sep or not module_name or not attr:
        raise ModelLoadError(f"factory {spec!r}: write it as package.module:function", FACTORY)
    try:
        with _importable_from_cwd():
            obj: Any = importlib.import_module(module_name)
        for part in attr.split("."):
            obj = getattr(obj, part)
    except (ImportError, AttributeError) as exc:
        raise ModelLoadError(
            f"factory {spec!r}: cannot import it ({exc}; looked on sys.path and in {os.getcwd()})",
            FACTORY,
        ) from None
    if not callable(obj):
        raise ModelLoadError(f"factory {spec!r} is not callable", FACTORY)
    return obj


def build_from_factory(spec: str) -> nn.Module:
    """Call the factory ``package.module:factory`` with no arguments; it must return an
    nn.Module."""
    factory = import_factory(spec)
    try:
        model = factory()
    except Exception as exc:  # noqa: BLE001 - user code: report whatever it raised in one line
        raise ModelLoadError(
            f"factory {spec!r} failed when called with no arguments ({type(exc).__name__}: {exc})",
            FACTORY,
        ) from None
    if not isinstance(model, nn.Module):
        raise ModelLoadError(
            f"factory {spec!r} returned a {type(model).__name__}, not a torch.nn.Module", FACTORY
        )
    return model


def load_model(
    path: str | Path | None = None, *, factory: str | None = None, trust_pickle: bool = False
) -> LoadedModel:
    """Load a model file (see module doc); with only ``factory``, a freshly built model."""
    if path is None:
        if factory is None:
            raise ModelLoadError(
                "give a model file, or a factory with factory='package.module:factory'", FACTORY
            )
        return LoadedModel(build_from_factory(factory), "factory", {"factory": factory})
    path = Path(path)
    if not path.is_file():
        raise ModelLoadError(f"{path}: no such file")
    data = path.read_bytes()
    if not data:
        raise ModelLoadError(f"{path}: the file is empty")
    if zipfile.is_zipfile(io.BytesIO(data)):
        with zipfile.ZipFile(io.BytesIO(data)) as zf:
            _check_zip_sizes(path, zf, len(data))
            names = zf.namelist()
            is_export = any(
                n.rsplit("/", 1)[-1] in ("archive_format", "serialized_exported_program.json")
                for n in names
            )
            if is_export:
                if not trust_pickle:
                    _check_export_archive(path, zf)
                return LoadedModel(_load_export(path, data), "export", {"file": str(path)})
    try:
        obj = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - torch raises many kinds; all mean "not a tensor file"
        if "unsupported global" not in str(exc).lower():
            raise ModelLoadError(
                f"{path}: corrupt or not a model file (expected {KINDS})"
            ) from None
        if not trust_pickle:
            raise ModelLoadError(
                f"{path} holds pickled Python objects (a full module?); {PICKLE_HINT}", TRUST_PICKLE
            ) from None
        obj = _unpickle(path, data)
    if isinstance(obj, nn.Module):
        return LoadedModel(obj, "pickle", {"file": str(path)})
    state = obj.get("state_dict", obj) if isinstance(obj, Mapping) else None
    if not (
        isinstance(state, Mapping)
        and state
        and all(isinstance(v, torch.Tensor) for v in state.values())
    ):
        if isinstance(obj, Mapping) and isinstance(obj.get("format"), str):
            raise ModelLoadError(
                f"{path}: a saved {obj['format'][:40]!r} file, not a model (expected {KINDS}); "
                "a chip saved with `nmhw deploy --save` is restored in Python with "
                "nmhw.deploy.load_chip(path)"
            )
        raise ModelLoadError(
            f"{path}: holds a {type(obj).__name__}, not a model or a state_dict (expected {KINDS})"
        )
    if factory is None:
        raise ModelLoadError(
            f"{path} is a state_dict, which holds no architecture; name the model's factory with "
            "factory='package.module:factory'",
            FACTORY,
        )
    model = build_from_factory(factory)
    try:
        model.load_state_dict(state, strict=True)
    except RuntimeError as exc:
        detail = " ".join(str(exc).split())[:300]
        raise ModelLoadError(
            f"{path} does not fit the model built by {factory}: {detail}"
        ) from None
    return LoadedModel(model, "state_dict", {"file": str(path), "factory": factory})


def exported_from_bytes(
    data: bytes, what: str = "embedded export archive"
) -> torch.export.ExportedProgram:
    """An exported program from archive bytes, with the same safety check as a file."""
    with zipfile.ZipFile(io.BytesIO(data)) as zf:
        _check_zip_sizes(Path(what), zf, len(data))
        _check_export_archive(Path(what), zf)
    return _load_export(Path(what), data)


def exported_to_bytes(program: torch.export.ExportedProgram) -> bytes:
    buffer = io.BytesIO()
    torch.export.save(program, buffer)
    return buffer.getvalue()


def _load_export(path: Path, data: bytes) -> torch.export.ExportedProgram:
    try:
        with warnings.catch_warnings():  # torch-internal deprecation noise
            warnings.simplefilter("ignore", FutureWarning)
            return torch.export.load(io.BytesIO(data))
    except Exception as exc:  # noqa: BLE001 - any failure means a corrupt archive
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelLoadError(f"{path}: corrupt torch.export archive ({first[:200]})") from None


def _unpickle(path: Path, data: bytes) -> Any:
    try:
        with _importable_from_cwd():  # the pickled classes' modules
            return torch.load(io.BytesIO(data), map_location="cpu", weights_only=False)
    except Exception as exc:  # noqa: BLE001 - unpickling can raise anything
        first = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ModelLoadError(f"{path}: cannot unpickle it ({first[:200]})") from None


MAX_INFLATION = 10
"""A model archive may unpack to at most this many times its size (plus ``INFLATION_SLACK_BYTES``):
``torch.save`` and ``torch.export.save`` store tensors uncompressed, so a real one stays near 1."""
INFLATION_SLACK_BYTES = 64 << 20


def _check_zip_sizes(path: Path, zf: zipfile.ZipFile, size: int) -> None:
    """Refuse a decompression bomb from the zip directory alone, before any member is read
    (``zipfile`` never inflates a member past the size the directory declares for it)."""
    declared = sum(info.file_size for info in zf.infolist())
    if declared > MAX_INFLATION * size + INFLATION_SLACK_BYTES:
        raise ModelLoadError(
            f"{path}: its members would inflate to {declared / 2**20:.0f} MiB from a "
            f"{size / 2**20:.1f} MiB file (over {MAX_INFLATION} times); refused unread as a "
            "decompression bomb"
        )


def _check_export_archive(path: Path, zf: zipfile.ZipFile) -> None:
    """Refuse an archive whose loading would unpickle anything or load compiled code."""

    def refuse(why: str) -> ModelLoadError:
        return ModelLoadError(
            f"{path}: this torch.export archive {why}; {PICKLE_HINT}", TRUST_PICKLE
        )

    for name in zf.namelist():
        if any(d in name for d in ("data/aotinductor/", "data/executorch/", "data/mtia")):
            raise refuse("contains compiled code")
        if name.endswith(".pt"):
            try:
                torch.load(io.BytesIO(zf.read(name)), map_location="cpu", weights_only=True)
            except Exception:  # noqa: BLE001 - whatever fails here would need unpickling
                raise refuse(f"holds pickled objects in {name}") from None
        elif name.endswith(("_weights_config.json", "_constants_config.json")):
            try:
                config = json.loads(zf.read(name))["config"]
                if not isinstance(config, dict) or not all(
                    isinstance(p, dict) for p in config.values()
                ):  # valid JSON of another shape: torch.export would fail deep inside
                    raise TypeError(name)
            except (ValueError, KeyError, TypeError):
                raise ModelLoadError(
                    f"{path}: corrupt torch.export archive ({name} is unreadable)"
                ) from None
            for fqn, payload in config.items():
                if payload.get("use_pickle") or (
                    name.endswith("_constants_config.json")
                    and not str(payload.get("path_name", "")).startswith("tensor_")
                ):
                    raise refuse(f"stores {fqn} as a pickled object")
