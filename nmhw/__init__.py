"""nmhw: run learning-to-learn on PCM in-memory-computing cores through pluggable backends."""

from importlib.metadata import PackageNotFoundError, version

from nmhw.core import CoreConfig, CoreDescription, MVMCore, ProgramReport
from nmhw.errors import (
    BackendNotFoundError,
    ConfigError,
    CoreInputError,
    NmhwError,
    PluginError,
    StateError,
)
from nmhw.hookspecs import hookimpl
from nmhw.registry import BackendInfo, available_backends, create_core
from nmhw.simulated import SimulatedCore

try:
    __version__ = version("nmhw")
except PackageNotFoundError:  # running from a source tree that was never installed
    __version__ = "0+unknown"

__all__ = [
    "BackendInfo",
    "BackendNotFoundError",
    "ConfigError",
    "CoreConfig",
    "CoreDescription",
    "CoreInputError",
    "MVMCore",
    "NmhwError",
    "PluginError",
    "ProgramReport",
    "SimulatedCore",
    "StateError",
    "__version__",
    "available_backends",
    "create_core",
    "hookimpl",
]
