"""The wire protocol between ``nmhw serve`` and the ``remote`` backend (version 2).

A message is one ZeroMQ multipart message: frame 0 is a UTF-8 JSON header, frames 1… are raw
little-endian arrays, each described in the header's ``arrays`` list by dtype and shape. Nothing
is ever unpickled: JSON carries the plain values, ``numpy.frombuffer`` reads the arrays after
their byte counts are checked against the declared shape, and inside JSON an array is referred to
as ``{"$array": i}``. A request header::

    {"v": 1, "id": 7, "op": "matvec", "token": "…", "core": 0,
     "args": {"rows": [0, 256], "cols": null},
     "arrays": [{"dtype": "float32", "shape": [100, 256]}]}

and its reply ``{"v": 1, "id": 7, "ok": true, "result": {"$array": 0}, "arrays": [...]}`` or
``{"v": 1, "id": 7, "ok": false, "error": {"code": "input", "message": "…"}}``.
A peer that speaks another ``v`` gets a ``protocol`` error naming both versions; a ``busy`` error
means the request was not run and may be sent again, whatever its operation. A ``hello``
with ``args: {"seed": S}`` and a ``core`` starts a reproducible session on that core (a fresh core
seeded ``S``); without arguments it only asks what the server hosts.
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Annotated, Any, Literal, TypeVar

import numpy as np
import torch
from pydantic import BaseModel, ConfigDict, Field, ValidationError
from pydantic_core import from_json, to_json

from nmhw.constants import SEED_LIMIT
from nmhw.errors import validation_summary
from nmhw.remote.errors import ProtocolError

PROTOCOL_VERSION = 2
"""2 added ``set_output_gain`` and the output gains in ``status``; a peer of another version is
refused with a message that names both."""
MAX_HEADER_BYTES = 1 << 20
"""A header holds a few plain values (a core state's config and stats at most)."""
MAX_ARRAYS = 64
MAX_NDIM = 8
MAX_TREE_DEPTH = 16
MAX_DIM = (1 << 31) - 1
"""Largest length of one array dimension: a declared shape is checked before it is used, so
even an empty frame cannot declare a dimension that numpy or torch cannot make."""
DEFAULT_MAX_MESSAGE_BYTES = 64 << 20
"""Default bound on one message (all frames): a 256 × 256 float32 block is 256 KiB."""
HEADER_ALLOWANCE_BYTES = 4096
"""Room for the JSON header in a message whose arrays are sized to the limit (below)."""
ARRAY_KEY = "$array"
COPY_BELOW_BYTES = 512 << 10
"""Frames smaller than this are copied when sent: pyzmq's zero-copy path hands each frame's release
to its garbage-collector thread, a thread wake-up that costs more than copying a 100 × 256 float32
batch (see docs/remote.md)."""

DTYPES: dict[str, np.dtype] = {
    name: np.dtype(code)
    for name, code in {
        "float32": "<f4",
        "float64": "<f8",
        "int8": "i1",
        "int16": "<i2",
        "int32": "<i4",
        "int64": "<i8",
        "uint8": "u1",
        "bool": "?",
    }.items()
}
DTYPE_NAMES: dict[np.dtype, str] = {d: n for n, d in DTYPES.items()}
DtypeName = Literal["float32", "float64", "int8", "int16", "int32", "int64", "uint8", "bool"]

Op = Literal[
    "hello",
    "program",
    "read",
    "matvec",
    "drift_correct",
    "advance_time",
    "status",
    "state",
    "load_state",
    "set_output_gain",
]
IDEMPOTENT_OPS = frozenset({"hello", "read", "matvec", "status", "state"})
"""Operations a client may resend after a timeout: repeating them changes no weights."""
MUTATING_OPS = frozenset(
    {"program", "drift_correct", "advance_time", "load_state", "set_output_gain"}
)
"""Operations after which the server persists the core's state."""


class _Strict(BaseModel):
    model_config = ConfigDict(strict=True, frozen=True, extra="forbid")


Count = Annotated[int, Field(ge=0, le=MAX_DIM)]
"""A dimension, core index or offset: bounded, so that no peer's 4,300-digit number reaches a
message that would have to print it."""


class ArraySpec(_Strict):
    dtype: DtypeName
    shape: Annotated[list[Count], Field(max_length=MAX_NDIM)]


class _Header(_Strict):
    v: int


HeaderT = TypeVar("HeaderT", bound=_Header)


class Request(_Header):
    id: int
    op: Op
    token: str | None = None
    core: Count | None = None
    args: dict[str, Any] = {}
    arrays: Annotated[list[ArraySpec], Field(max_length=MAX_ARRAYS)] = []


class ErrorInfo(_Strict):
    code: str
    message: str


class Reply(_Header):
    id: int | None
    ok: bool
    result: Any = None
    error: ErrorInfo | None = None
    arrays: Annotated[list[ArraySpec], Field(max_length=MAX_ARRAYS)] = []


class Hello(_Strict):
    """The server's answer to ``hello``: what it hosts, so clients plan without knowing it is
    remote."""

    protocol: int
    cores: Annotated[int, Field(ge=1)]
    descriptions: list[dict[str, Any]]
    max_message_bytes: Annotated[int, Field(ge=1024)]
    persistent: bool = Field(description="whether core states survive a server restart")


# ---------------------------------------------------------------------- per-operation arguments
Index = Annotated[int, Field(ge=-MAX_DIM, le=MAX_DIM)]
"""A region's bound: negative ones reach check_region, which says what is allowed."""
Span = Annotated[list[Index], Field(min_length=2, max_length=2)]
"""A region ``[start, stop)`` of rows or columns; ``None`` means all."""


class RegionArgs(_Strict):
    rows: Span | None = None
    cols: Span | None = None


class ProgramArgs(_Strict):
    row: Count = 0
    col: Count = 0
    only_changed: bool = True


class ColumnsArgs(_Strict):
    cols: Span | None = None


class AdvanceTimeArgs(_Strict):
    seconds: float


class NoArgs(_Strict):
    pass


class HelloArgs(_Strict):
    seed: int | None = Field(
        None,
        ge=0,
        lt=SEED_LIMIT,
        description="start a reproducible session: the header's core becomes a fresh core of "
        "its backend and config with this seed (what it held is discarded)",
    )


class LoadStateArgs(_Strict):
    state: dict[str, Any]


OP_ARGS: dict[str, type[_Strict]] = {
    "hello": HelloArgs,
    "program": ProgramArgs,
    "read": RegionArgs,
    "matvec": RegionArgs,
    "drift_correct": NoArgs,
    "advance_time": AdvanceTimeArgs,
    "status": NoArgs,
    "state": NoArgs,
    "load_state": LoadStateArgs,
    "set_output_gain": ColumnsArgs,
}


def validate(model: type[BaseModel], data: Any, what: str) -> Any:
    """``model.model_validate(data)`` with a :class:`ProtocolError` that names ``what`` and each
    failing field, showing only those fields' values (pydantic's own text repeats the whole
    input, the header's token included)."""
    try:
        return model.model_validate(data)
    except ValidationError as exc:
        raise ProtocolError(f"invalid {what}: {validation_summary(exc, model)}") from None


# ---------------------------------------------------------------------- trees of values and arrays
_JSON_SCALARS = frozenset({bool, int, float, str})
"""Types ``encode_tree`` passes through at once (exact types: subclasses take the slow path)."""


def encode_tree(obj: Any, arrays: list[np.ndarray], depth: int = 0) -> Any:
    """``obj`` as JSON values, each tensor/array replaced by ``{"$array": i}`` and appended to
    ``arrays``."""
    if depth > MAX_TREE_DEPTH:
        raise TypeError(f"value nested deeper than {MAX_TREE_DEPTH} levels")
    if obj is None or type(obj) in _JSON_SCALARS:
        return obj
    if isinstance(obj, torch.Tensor):
        obj = obj.numpy(force=True)  # detached, on the CPU
    if isinstance(obj, np.ndarray):
        name = DTYPE_NAMES.get(obj.dtype) or DTYPE_NAMES.get(obj.dtype.newbyteorder("<"))
        if name is None:
            raise TypeError(
                f"arrays of dtype {obj.dtype} cannot travel; use one of {sorted(DTYPES)}"
            )
        arrays.append(np.ascontiguousarray(obj, dtype=DTYPES[name]))
        return {ARRAY_KEY: len(arrays) - 1}
    # Containers pass their plain scalars through without a call per element (as deep as allowed).
    if isinstance(obj, dict):
        if not all(isinstance(k, str) for k in obj) or ARRAY_KEY in obj:
            raise TypeError(f"dict keys must be strings other than {ARRAY_KEY!r}")
        if obj and depth >= MAX_TREE_DEPTH:
            raise TypeError(f"value nested deeper than {MAX_TREE_DEPTH} levels")
        return {
            k: v if v is None or type(v) in _JSON_SCALARS else encode_tree(v, arrays, depth + 1)
            for k, v in obj.items()
        }
    if isinstance(obj, (list, tuple)):
        if obj and depth >= MAX_TREE_DEPTH:
            raise TypeError(f"value nested deeper than {MAX_TREE_DEPTH} levels")
        return [
            v if v is None or type(v) in _JSON_SCALARS else encode_tree(v, arrays, depth + 1)
            for v in obj
        ]
    if isinstance(obj, (np.integer, np.floating, np.bool_)):
        return obj.item()
    if isinstance(obj, (bool, int, float, str)):
        return obj
    raise TypeError(
        f"a {type(obj).__name__} cannot travel; send tensors, numbers, strings, lists, dicts"
    )


def decode_tree(obj: Any, arrays: Sequence[torch.Tensor], depth: int = 0) -> Any:
    """Inverse of :func:`encode_tree`: ``{"$array": i}`` becomes ``arrays[i]``."""
    if depth > MAX_TREE_DEPTH:
        raise ProtocolError(f"value nested deeper than {MAX_TREE_DEPTH} levels")
    if isinstance(obj, dict):
        if ARRAY_KEY in obj:
            i = obj[ARRAY_KEY]
            if len(obj) != 1 or type(i) is not int or not 0 <= i < len(arrays):
                raise ProtocolError(f"bad array reference {obj!r} ({len(arrays)} arrays sent)")
            return arrays[i]
        return {k: decode_tree(v, arrays, depth + 1) for k, v in obj.items()}
    if isinstance(obj, list):
        return [decode_tree(v, arrays, depth + 1) for v in obj]
    return obj


# ---------------------------------------------------------------------- frames
def pack(header: dict[str, Any], *, arrays: Sequence[Any] = (), **trees: Any) -> list[Any]:
    """Frames of a message: ``header`` plus each tree in ``trees`` (tensors inside become
    references) and the extra ``arrays``, all array data appended as raw frames."""
    out: list[np.ndarray] = []
    for a in arrays:
        encode_tree(a, out)
    body = dict(header)
    for key, tree in trees.items():  # plain loops: a comprehension is one more call per message
        body[key] = encode_tree(tree, out)
    specs = body["arrays"] = []
    for a in out:
        specs.append({"dtype": DTYPE_NAMES[a.dtype], "shape": list(a.shape)})
    # NaN is written as Python's json writes it (the core refuses it); arrays go as their buffers.
    return [to_json(body, inf_nan_mode="constants"), *out]


def vectors_that_fit(max_message_bytes: int, floats_per_vector: int) -> int:
    """Float32 vectors of ``floats_per_vector`` that fit one message: the client splits matvec
    batches to this for requests and replies, the server refuses a matvec whose reply would not."""
    return max(0, (max_message_bytes - HEADER_ALLOWANCE_BYTES) // (4 * floats_per_vector))


def check_frames(frames: Sequence[Any], max_message_bytes: int) -> list[memoryview]:
    """Views of a message's frames, after its frame count and sizes are checked."""
    if not frames:
        raise ProtocolError("empty message")
    if len(frames) > MAX_ARRAYS + 1:
        raise ProtocolError(
            f"{len(frames)} frames; a message has a header and at most {MAX_ARRAYS} arrays"
        )
    views = []
    total = 0
    for f in frames:
        views.append(v := memoryview(f))
        total += v.nbytes
    if total > max_message_bytes:
        raise ProtocolError(
            f"message of {total} bytes exceeds the limit of {max_message_bytes}; "
            "send smaller blocks"
        )
    if views[0].nbytes > MAX_HEADER_BYTES:
        raise ProtocolError(f"header of {views[0].nbytes} bytes exceeds {MAX_HEADER_BYTES}")
    return views


def read_header(view: memoryview) -> dict[str, Any]:
    """The JSON object in a header frame, its protocol version checked."""
    try:
        header = from_json(view.tobytes())
    except ValueError:
        raise ProtocolError(
            "frame 0 is not a UTF-8 JSON header; is this an nmhw client/server?"
        ) from None
    if not isinstance(header, dict):
        raise ProtocolError("the header must be a JSON object")
    if header.get("v") != PROTOCOL_VERSION:
        raise ProtocolError(
            f"protocol version {header.get('v')!r:.40} received, this side speaks "
            f"{PROTOCOL_VERSION}; install matching nmhw versions on client and server"
        )
    return header


def parse_header(model: type[HeaderT], view: memoryview) -> HeaderT | None:
    """``view`` parsed and validated as ``model`` in one pass (pydantic-core reads the JSON
    straight into the model), or None if it is not a valid header of this protocol version:
    the caller then takes the step-by-step path (:func:`read_header`, :func:`validate`), whose
    errors say what is wrong. Both paths accept exactly the same headers."""
    try:
        header = model.model_validate_json(view.tobytes())
    except ValidationError:
        return None
    return header if header.v == PROTOCOL_VERSION else None


def decode_arrays(specs: Sequence[ArraySpec], frames: Sequence[memoryview]) -> list[torch.Tensor]:
    """Tensors from raw frames, each frame's byte count checked against its declared dtype and
    shape.

    The tensors share the frames' memory where it is writable (a received ZeroMQ frame is, and
    belongs to its receiver alone), so nothing is copied; read-only buffers are copied."""
    if len(specs) != len(frames):
        raise ProtocolError(
            f"header declares {len(specs)} arrays but {len(frames)} array frames came"
        )
    tensors = []
    for i, (spec, frame) in enumerate(zip(specs, frames, strict=True)):
        dtype = DTYPES[spec.dtype]
        if math.prod(max(n, 1) for n in spec.shape) > MAX_DIM:  # numpy's limit, even if empty
            raise ProtocolError(f"array {i} has too many elements for its shape {spec.shape}")
        expected = math.prod(spec.shape) * dtype.itemsize
        if frame.nbytes != expected:
            raise ProtocolError(
                f"array {i} ({spec.dtype}, shape {spec.shape}) needs {expected} bytes, "
                "its frame has "
                f"{frame.nbytes} (truncated or padded)"
            )
        if (
            spec.dtype == "bool"
        ):  # a bool frame may hold any byte; normalise to 0/1 rather than trust it
            arr = np.frombuffer(frame, np.uint8) != 0
        else:
            arr = np.frombuffer(frame, dtype)
            if frame.readonly:
                arr = arr.copy()
        tensors.append(torch.from_numpy(arr.reshape(spec.shape)))
    return tensors
