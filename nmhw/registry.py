"""The backend registry: every backend, built-in or third-party, arrives through one hook.

Plugins are modules registered under the entry-point group ``nmhw.backends`` (the built-ins in
this project's own ``pyproject.toml``), so nmhw never imports a concrete backend. The manager is
built on first use; a plugin that fails to import or misbehaves is reported and skipped, and the
others still load. Two backends with one name are refused with both origins named.
"""

from __future__ import annotations

import functools
import importlib.metadata as md
import json
import types
import typing
import warnings
from collections.abc import Iterable
from typing import Any, Literal, NamedTuple

import pluggy
from pydantic import BaseModel, ConfigDict, ValidationError

from nmhw import hookspecs
from nmhw.core import MVMCore
from nmhw.errors import BackendNotFoundError, ConfigError, PluginError
from nmhw.logs import get_logger

log = get_logger(__name__)


def parse_backend_options(options: Iterable[str], what: str = "backend option") -> dict[str, Any]:
    """``["preset=pcmlike", "adc_headroom=2"]`` → ``{"preset": "pcmlike", "adc_headroom": 2}``:
    values are read as JSON when they parse (numbers, booleans), else kept as strings."""
    config: dict[str, Any] = {}
    for option in options:
        key, sep, value = option.partition("=")
        if not sep or not key:
            raise ConfigError(f"{what} {option!r}: write it as KEY=VALUE")
        try:
            config[key] = json.loads(value)
        except json.JSONDecodeError:
            config[key] = value
    return config


class BackendSpec(NamedTuple):
    """A backend named with its options, one syntax everywhere:
    ``pcm:preset=pcmlike,adc_headroom=2``.

    A (name, options) pair, so ``name, options = BackendSpec.parse(text)`` reads naturally."""

    name: str
    options: dict[str, Any]

    @classmethod
    def parse(cls, text: str) -> BackendSpec:
        """``"pcm:preset=pcmlike,adc_headroom=2"`` → ``("pcm", {...})``; a bare name has none."""
        name, _, options = text.partition(":")
        if not name:
            raise ConfigError(f"backend {text!r}: write it as NAME or NAME:KEY=VALUE,...")
        split = options.split(",") if options else []
        return cls(name, parse_backend_options(split, what=f"backend {text!r}:"))

    def __str__(self) -> str:
        """The inverse of :meth:`parse`, for labels."""
        if not self.options:
            return self.name
        return self.name + ":" + ",".join(f"{k}={v}" for k, v in self.options.items())

    def label(self, computes_on: str | None = None) -> str:
        """The backend's name for tables: its spec, or for one that reaches cores elsewhere
        (``computes_on``, what its cores describe, differs from ``name``) the hosted backend and
        the host, ``pcm @ 127.0.0.1:5555``, without tokens or file paths."""
        if computes_on is None or computes_on == self.name:
            return str(self)
        host = str(self.options.get("url", "")).removeprefix("tcp://")
        return f"{computes_on} @ {host}" if host else f"{computes_on} via {self.name}"


class BackendInfo(BaseModel):
    """One registered backend, as ``nmhw backends`` lists it."""

    model_config = ConfigDict(frozen=True, arbitrary_types_allowed=True)

    name: str
    description: str
    plugin: str
    distribution: str | None
    version: str | None
    core_class: type[MVMCore]

    @property
    def origin(self) -> str:
        if self.distribution is None:
            return f"plugin {self.plugin}"
        if self.distribution == "nmhw":
            return "built-in"
        return f"{self.distribution} {self.version}"

    @property
    def local(self) -> bool:
        """Whether a core can be made without options (``remote`` needs a server's url)."""
        return not any(f.is_required() for f in self.core_class.Config.model_fields.values())

    def restorable_options(self) -> frozenset[str]:
        """The options a saved file may set: those holding only numbers, booleans or fixed
        choices, and those a backend marks ``json_schema_extra={"restorable": True}`` (the torch
        device). Any other (a url, a file path, a token) could make loading the file connect
        somewhere or read a local file, so it has to come from the caller."""
        fields = self.core_class.Config.model_fields
        return frozenset(
            name
            for name, f in fields.items()
            if _inert(f.annotation)
            or (isinstance(f.json_schema_extra, dict) and f.json_schema_extra.get("restorable"))
        )

    def public(self) -> dict[str, Any]:
        """JSON-friendly fields."""
        return {
            "name": self.name,
            "description": self.description,
            "origin": self.origin,
            "distribution": self.distribution,
            "version": self.version,
            "plugin": self.plugin,
            "class": f"{self.core_class.__module__}.{self.core_class.__qualname__}",
        }


def _inert(annotation: Any) -> bool:
    """Whether a field of this type can only hold numbers, booleans, None or a ``Literal``."""
    origin = typing.get_origin(annotation)
    if origin is Literal:
        return True
    if origin in (typing.Union, types.UnionType):
        return all(_inert(a) for a in typing.get_args(annotation))
    return annotation in (bool, int, float, type(None))


class Registry:
    """Backends found through a plugin manager; build with :meth:`from_entry_points` or a list."""

    def __init__(self, plugins: Iterable[tuple[str, object, md.Distribution | None]] = ()) -> None:
        self.plugin_manager = pluggy.PluginManager(hookspecs.PROJECT)
        self.plugin_manager.add_hookspecs(hookspecs)
        self.problems: list[str] = []
        self._backends: dict[str, BackendInfo] = {}
        self._conflicts: dict[str, list[BackendInfo]] = {}
        for plugin_name, plugin, dist in plugins:
            self.add_plugin(plugin_name, plugin, dist)

    @classmethod
    def from_entry_points(cls, group: str = hookspecs.ENTRY_POINT_GROUP) -> Registry:
        registry = cls()
        for ep in md.entry_points(group=group):
            try:
                plugin = ep.load()
            except Exception as exc:  # a broken plugin must not hide the others
                registry._problem(
                    f"backend plugin {ep.name!r} ({ep.value}) failed to import: {exc!r}"
                )
                continue
            registry.add_plugin(ep.name, plugin, ep.dist)
        return registry

    def add_plugin(
        self, plugin_name: str, plugin: object, dist: md.Distribution | None = None
    ) -> None:
        try:
            self.plugin_manager.register(plugin, name=plugin_name)
        except ValueError as exc:
            self._problem(f"backend plugin {plugin_name!r} could not be registered: {exc}")
            return
        impls = [
            impl
            for impl in self.plugin_manager.hook.nmhw_register_backends.get_hookimpls()
            if impl.plugin_name == plugin_name
        ]
        for impl in impls:
            try:
                classes = list(impl.function())
            except Exception as exc:
                self._problem(
                    f"backend plugin {plugin_name!r} raised in nmhw_register_backends: {exc!r}"
                )
                continue
            for core_class in classes:
                self._add_backend(plugin_name, core_class, dist)

    def _add_backend(
        self, plugin_name: str, core_class: object, dist: md.Distribution | None
    ) -> None:
        if not (isinstance(core_class, type) and issubclass(core_class, MVMCore)):
            self._problem(
                f"backend plugin {plugin_name!r} returned {core_class!r}, not an MVMCore subclass"
            )
            return
        name = getattr(core_class, "name", None)
        if not isinstance(name, str) or not name:
            self._problem(
                f"backend plugin {plugin_name!r}: {core_class.__qualname__} has no 'name'"
            )
            return
        doc = (core_class.__doc__ or "").strip().splitlines()
        info = BackendInfo(
            name=name,
            description=doc[0] if doc else "",
            plugin=plugin_name,
            distribution=dist.metadata["Name"] if dist is not None else None,
            version=dist.version if dist is not None else None,
            core_class=core_class,
        )
        if name in self._backends or name in self._conflicts:
            claimants = self._conflicts.setdefault(
                name, [self._backends.pop(name)] if name in self._backends else []
            )
            claimants.append(info)
            self._problem(self._conflict_message(name))
            return
        self._backends[name] = info

    def _conflict_message(self, name: str) -> str:
        who = " and ".join(f"{i.origin} (plugin {i.plugin})" for i in self._conflicts[name])
        return (
            f"several plugins register a backend named {name!r}: {who}; "
            "uninstall or rename all but one"
        )

    def _problem(self, message: str) -> None:
        self.problems.append(message)
        log.warning("backend_plugin_problem", problem=message)
        warnings.warn(message, RuntimeWarning, stacklevel=3)

    def backends(self) -> dict[str, BackendInfo]:
        return dict(sorted(self._backends.items()))

    def get(self, name: str) -> BackendInfo:
        if name in self._conflicts:
            raise PluginError(self._conflict_message(name))
        try:
            return self._backends[name]
        except KeyError:
            known = ", ".join(sorted(self._backends)) or "none"
            raise BackendNotFoundError(
                f"no backend named {name!r} is registered (available: {known}); "
                "install the distribution that provides it or check `nmhw backends`"
            ) from None

    def create_core(self, name: str, *, seed: int | None = None, **config: Any) -> MVMCore:
        core_class = self.get(name).core_class
        try:
            cfg = core_class.Config(**config)
        except ValidationError as exc:
            raise ConfigError.from_validation(
                exc, f"invalid configuration for backend {name!r}", core_class.Config
            ) from None
        return core_class(cfg, seed=seed)


@functools.cache
def default_registry() -> Registry:
    """The registry of installed entry points, built once on first use."""
    return Registry.from_entry_points()


def available_backends() -> dict[str, BackendInfo]:
    """Installed backends by name."""
    return default_registry().backends()


def local_backends() -> list[str]:
    """Names of the installed backends whose cores need no options: what runs here by default."""
    return [name for name, info in available_backends().items() if info.local]


def create_core(name: str, *, seed: int | None = None, **config: Any) -> MVMCore:
    """A new core of backend ``name``; ``config`` is validated against the backend's ``Config``."""
    return default_registry().create_core(name, seed=seed, **config)
