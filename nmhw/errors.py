"""Exceptions users can catch; each message says what to do."""

from __future__ import annotations

from pydantic import BaseModel, ValidationError


class NmhwError(Exception):
    """Base of every error nmhw raises on purpose."""


class CoreInputError(NmhwError, ValueError):
    """A tensor or region handed to a core is malformed (shape, dtype, NaN, out of bounds)."""


class BackendNotFoundError(NmhwError, KeyError):
    """No registered backend has the requested name."""

    def __str__(self) -> str:  # KeyError would quote the message
        return str(self.args[0])


class PluginError(NmhwError):
    """A backend plugin is broken or conflicts with another."""


class StateError(NmhwError):
    """A saved state is unreadable, corrupt or belongs to another kind of core."""


class PickleRefused(StateError):
    """A file that only unpickling code could read: nmhw never does (callers may add which
    command reads such a file safely)."""


class ConfigError(NmhwError, ValueError):
    """A configuration value is invalid; the message lists which and why."""

    @classmethod
    def from_validation(
        cls, exc: ValidationError, what: str, model: type[BaseModel] | None = None
    ) -> ConfigError:
        """One line from pydantic's several: each field, the value given, and what is allowed
        (for an unknown field, the ``model``'s fields)."""
        return cls(f"{what}: {validation_summary(exc, model)}")


def validation_summary(exc: ValidationError, model: type[BaseModel] | None = None) -> str:
    """``field=value: what is allowed`` for each error of ``exc``, joined by ``; ``."""
    parts = []
    for error in exc.errors(include_url=False):
        field = ".".join(str(p) for p in error["loc"]) or "value"
        given = ""  # (a missing field's "input" is the object that lacks it)
        if "input" in error and error["loc"] and error["type"] != "missing":
            given = "=" + _short_repr(error["input"])
        if error["type"] == "extra_forbidden" and model is not None:
            allowed = f"not an option (allowed: {', '.join(sorted(model.model_fields))})"
        else:
            allowed = error["msg"][0].lower() + error["msg"][1:]
        parts.append(f"{field}{given}: {allowed}")
    return "; ".join(parts)


def _short_repr(value: object, limit: int = 60) -> str:
    """``repr(value)`` on one line of at most ``limit`` characters (a tensor's is many)."""
    try:
        text = " ".join(repr(value).split())
    except ValueError:  # an int past Python's 4,300-digit limit for conversion to text
        return f"<a {type(value).__name__} too long to show>"
    return text if len(text) <= limit else text[: limit - 1] + "…"
