"""Errors of the deployment stack; each is an ``NmhwError`` whose message says what to do."""

from __future__ import annotations

from typing import Any

from nmhw.errors import NmhwError


class DeployError(NmhwError):
    """An error of the deployment stack. Where one argument would fix it, ``fix`` is that
    ``(parameter, value)``, named in the message too, so a front end can add its own spelling of
    it (``nmhw deploy`` names the flag)."""

    def __init__(self, message: str, fix: tuple[str, Any] | None = None) -> None:
        super().__init__(message)
        self.fix = fix


class ModelLoadError(DeployError):
    """A model file is missing, empty, corrupt, of an unknown kind, or would run code to load."""


class UnsupportedLayerError(DeployError):
    """A layer holds a matrix–vector multiplication the stack cannot put on a crossbar."""


class MappingError(DeployError):
    """The model's weight matrices do not fit onto the cores; the message says how many would do."""
