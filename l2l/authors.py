"""Reading the study authors' released weights without running what their pickles name.

Their files (``shared/authors-checkpoints/``) pickle ``functools.partial(ResourceVariable,
initial_value=<numpy array>, name=..., ...)`` objects; ``pickle.load`` would import TensorFlow
and call whatever the file names. :func:`read_authors_weights` resolves only an allow-list:
numpy's array construction (non-object dtypes, all arrays together no larger than the file),
``functools.partial`` and the two TensorFlow names, each mapped to an inert stand-in that just
keeps its arguments. Any other global, or a partial of anything but a variable, is refused
before it is built.
"""

from __future__ import annotations

import functools
import math
import os
import pickle
from pathlib import Path
from typing import Any

import numpy as np

from nmhw.errors import StateError

MAX_FILE_BYTES = 64 * 2**20
"""Both released files are under 4 MB; anything far larger is not one of them."""


class _Variable:
    """Stands in for TensorFlow's ``ResourceVariable``: a name the partial points at, never
    called."""


class _DType:
    """Stands in for ``tensorflow.as_dtype(...)``: remembers what it was given."""

    def __init__(self, spec: Any) -> None:
        self.spec = spec


class _Partial:
    """Stands in for ``functools.partial``: keeps the keyword arguments, calls nothing."""

    def __init__(self, func: Any) -> None:
        if func is not _Variable:
            raise pickle.UnpicklingError("a partial of something other than a variable")
        self.kwargs: dict[str, Any] = {}

    def __setstate__(self, state: tuple) -> None:
        func, args, kwargs, _ = state
        if func is not _Variable or args or not isinstance(kwargs, dict):
            raise pickle.UnpicklingError("a partial that is not a plain variable definition")
        self.kwargs = dict(kwargs)

    def __call__(self, *args: Any, **kwargs: Any) -> _Partial:
        """A variable's pickle rebuilds it by calling its partial with nothing: keep the partial."""
        if args or kwargs:
            raise pickle.UnpicklingError("a variable rebuilt with extra arguments")
        return self


def _plain_dtype(dtype: Any) -> np.dtype:
    dtype = np.dtype(dtype)
    if dtype.hasobject:
        raise pickle.UnpicklingError("an array of Python objects")
    return dtype


class _ArrayBudget:
    """The bytes of array data one file may still build: all its arrays together hold no more
    than the file itself, so a few bytes naming many large shapes cannot fill the memory."""

    def __init__(self, nbytes: int) -> None:
        self.left = nbytes

    def take(self, shape: Any, dtype: np.dtype) -> None:
        nbytes = math.prod(np.atleast_1d(shape).tolist()) * dtype.itemsize
        if nbytes > self.left:
            raise pickle.UnpicklingError("arrays larger than the file could hold")
        self.left -= nbytes


def _ndarray(budget: _ArrayBudget, shape: Any, dtype: Any = float) -> np.ndarray:
    """``numpy.ndarray(shape, dtype)`` as a pickle may call it, within the file's ``budget``."""
    dtype = _plain_dtype(dtype)
    budget.take(shape, dtype)
    return np.ndarray.__new__(np.ndarray, shape, dtype)


def _reconstruct(budget: _ArrayBudget, subtype: Any, shape: Any, dtype: Any) -> np.ndarray:
    """numpy's ``_reconstruct`` for plain ndarrays; the pickle's BUILD then fills the data."""
    if not (isinstance(subtype, functools.partial) and subtype.func is _ndarray):
        raise pickle.UnpicklingError("an array subclass")
    return _ndarray(budget, shape, dtype)


def _frombuffer(
    budget: _ArrayBudget, buffer: Any, dtype: Any, shape: Any, order: str
) -> np.ndarray:
    """numpy's ``_frombuffer`` (protocol-5 arrays) for non-object dtypes."""
    array = np.frombuffer(buffer, dtype=_plain_dtype(dtype))
    budget.take(array.shape, array.dtype)
    return array.reshape(shape, order=order).copy()


def _dtype(spec: Any, align: bool = False, copy: bool = False) -> np.dtype:
    return _plain_dtype(np.dtype(spec, align, copy))


_ALLOWED: dict[tuple[str, str], Any] = {
    ("functools", "partial"): _Partial,
    ("tensorflow.python.ops.resource_variable_ops", "ResourceVariable"): _Variable,
    ("tensorflow.python.framework.dtypes", "as_dtype"): _DType,
    ("numpy", "dtype"): _dtype,
}
_BUILDS_ARRAYS: dict[tuple[str, str], Any] = {("numpy", "ndarray"): _ndarray}
"""Allowed names that build arrays: each is given the file's :class:`_ArrayBudget`."""
for _module in ("numpy.core", "numpy._core"):
    _BUILDS_ARRAYS[(f"{_module}.multiarray", "_reconstruct")] = _reconstruct
    _BUILDS_ARRAYS[(f"{_module}.numeric", "_frombuffer")] = _frombuffer


class _AllowListUnpickler(pickle.Unpickler):
    def __init__(self, file: Any, array_bytes: int) -> None:
        super().__init__(file)
        self._budget = _ArrayBudget(array_bytes)

    def find_class(self, module: str, name: str) -> Any:
        if (module, name) in _BUILDS_ARRAYS:
            return functools.partial(_BUILDS_ARRAYS[(module, name)], self._budget)
        try:
            return _ALLOWED[(module, name)]
        except KeyError:
            raise pickle.UnpicklingError(
                f"it names {module}.{name}, which is not on the allow-list"
            ) from None


def read_authors_weights(path: str | os.PathLike[str]) -> dict[str, np.ndarray]:
    """The float32 arrays of one of the authors' weight pickles, by variable name.

    The robot-arm file is a dict (its keys are the names); the Omniglot file is a list, named by
    each variable's own ``name`` (``kernel1`` … ``kernel5``). Raises :class:`StateError` with one
    line for anything else, before any of it runs.
    """
    path = Path(path)
    if not path.is_file():
        raise StateError(f"{path}: no such file")
    if path.stat().st_size > MAX_FILE_BYTES:
        raise StateError(
            f"{path}: {path.stat().st_size} bytes; the authors' weight files are < 4 MB"
        )
    try:
        with path.open("rb") as fh:
            data = _AllowListUnpickler(fh, path.stat().st_size).load()
    except Exception as exc:  # malformed, truncated or hostile: all are refused alike
        raise StateError(
            f"{path}: refused, not one of the authors' weight pickles ({exc})"
        ) from None
    if isinstance(data, dict):
        items = list(data.items())
    elif isinstance(data, list):
        items = [(getattr(v, "kwargs", {}).get("name"), v) for v in data]
    else:
        raise StateError(
            f"{path}: refused, holds a {type(data).__name__}, not a list or dict of variables"
        )
    weights: dict[str, np.ndarray] = {}
    for name, variable in items:
        value = variable.kwargs.get("initial_value") if isinstance(variable, _Partial) else None
        if not isinstance(name, str) or not isinstance(value, np.ndarray):
            raise StateError(
                f"{path}: refused, an entry is not a named variable with an array value"
            )
        if not np.issubdtype(value.dtype, np.floating) or not np.isfinite(value).all():
            raise StateError(f"{path}: variable {name!r} is not a finite float array")
        weights[name] = value.astype(np.float32)
    return weights
