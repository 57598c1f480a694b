"""The wire format: trees of values and arrays round-trip exactly; malformed frames are refused."""

from __future__ import annotations

import json

import numpy as np
import pytest
import torch
from pydantic_core import to_json

import nmhw
from nmhw.core import CoreDescription
from nmhw.remote import HostedCores
from nmhw.remote.errors import ProtocolError
from nmhw.remote.protocol import (
    DTYPES,
    PROTOCOL_VERSION,
    ArraySpec,
    Hello,
    Request,
    check_frames,
    decode_arrays,
    decode_tree,
    pack,
    parse_header,
    read_header,
    validate,
)

LIMIT = 1 << 20


def round_trip(tree):
    frames = [bytes(f) for f in pack({"v": PROTOCOL_VERSION, "id": 1}, result=tree)]
    views = check_frames(frames, LIMIT)
    header = read_header(views[0])
    specs = [ArraySpec.model_validate(s) for s in header["arrays"]]
    return decode_tree(header["result"], decode_arrays(specs, views[1:]))


@pytest.mark.parametrize("dtype", sorted(DTYPES))
def test_every_dtype_round_trips_exactly(dtype):
    a = (np.arange(24).reshape(2, 3, 4) % 3).astype(DTYPES[dtype])
    out = round_trip({"a": a})["a"]
    assert out.shape == (2, 3, 4)
    assert np.array_equal(out.numpy(), a)


def test_a_core_state_like_tree_round_trips():
    state = {
        "format": "x",
        "seed": 2**62,
        "time_s": 1.5,
        "stats": {"mvms": 3},
        "generator": torch.Generator().get_state(),
        "target": torch.rand(4, 5),
        "programmed": torch.rand(4, 5) > 0.5,
        "tensors": {"w": torch.rand(4, 5)},
        "list": [1, None, True],
    }
    out = round_trip(state)
    for key in ("generator", "target", "programmed"):
        assert torch.equal(out[key], state[key])
    assert torch.equal(out["tensors"]["w"], state["tensors"]["w"])
    assert {k: out[k] for k in ("format", "seed", "time_s", "stats", "list")} == {
        k: state[k] for k in ("format", "seed", "time_s", "stats", "list")
    }


def test_descriptions_in_hello_hold_the_fields_of_core_description_and_read_back_equal():
    """A description travels as its fields alone (``exact`` is derived from the bits), so a
    peer of this protocol version reads what it always did, and the client gets it back equal."""
    cores = [nmhw.create_core("pcm", seed=0, rows=8, cols=4), nmhw.create_core("ideal", seed=0)]
    hello = Hello(
        protocol=PROTOCOL_VERSION,
        cores=2,
        descriptions=HostedCores(cores).describe(),
        max_message_bytes=LIMIT,
        persistent=False,
    )
    sent = round_trip(hello.model_dump(mode="json"))
    fields = {"backend", "rows", "cols", "weight_bits", "input_bits", "output_bits", "drifts"}
    assert [set(d) for d in sent["descriptions"]] == [fields | {"devices_per_cell"}] * 2
    got = [CoreDescription.model_validate(d) for d in Hello.model_validate(sent).descriptions]
    assert got == [c.describe() for c in cores]
    assert [(d.exact, d.drifts, d.devices_per_cell) for d in got] == [
        (False, True, 4),
        (True, False, 4),
    ]


@pytest.mark.parametrize("left_out", ["output_bits", "drifts"])
def test_a_hosted_description_without_its_bits_is_refused_not_taken_as_exact(left_out):
    """The description's defaults (exact, no drift) are for simulations that say nothing; a
    server must say everything, or a client would plan a drifting 8-bit core as an exact one."""
    from backends.remote.core import RemoteConfig, RemoteCore

    full = nmhw.create_core("pcm", seed=0, rows=8, cols=4).describe().model_dump()
    given = {k: v for k, v in full.items() if k != left_out}
    hello = Hello(
        protocol=PROTOCOL_VERSION,
        cores=1,
        descriptions=[given],
        max_message_bytes=LIMIT,
        persistent=False,
    )
    config = RemoteConfig(url="127.0.0.1:5555", token="t" * 43)
    with pytest.raises(ProtocolError, match=left_out):
        RemoteCore._fit(config, 0, hello)
    old_server = {k: v for k, v in full.items() if k != "devices_per_cell"}  # it sent no count
    described, _ = RemoteCore._fit(
        config, 0, hello.model_copy(update={"descriptions": [old_server]})
    )
    assert described.devices_per_cell == 4 and not described.exact


@pytest.mark.parametrize(
    "bad", [object(), {1: 2}, {"$array": 0}, torch.zeros(2, dtype=torch.complex64)]
)
def test_values_that_cannot_travel_are_refused_before_sending(bad):
    with pytest.raises(TypeError):
        pack({"v": PROTOCOL_VERSION}, result=bad)


def frames_for(spec_shape, nbytes, dtype="float32"):
    header = {"v": PROTOCOL_VERSION, "arrays": [{"dtype": dtype, "shape": spec_shape}]}
    return [json.dumps(header).encode(), b"\0" * nbytes]


@pytest.mark.parametrize("nbytes", [0, 39, 41, 400])
def test_truncated_or_padded_array_frames_are_refused(nbytes):
    views = check_frames(frames_for([2, 5], nbytes), LIMIT)
    specs = [ArraySpec.model_validate(s) for s in read_header(views[0])["arrays"]]
    with pytest.raises(ProtocolError, match="needs 40 bytes"):
        decode_arrays(specs, views[1:])


def test_bool_frames_are_normalised_to_zero_and_one():
    header = json.dumps({"v": PROTOCOL_VERSION}).encode()
    views = check_frames([header, bytes([0, 1, 2, 255])], LIMIT)
    (t,) = decode_arrays([ArraySpec(dtype="bool", shape=[4])], views[1:])
    assert t.tolist() == [False, True, True, True]
    assert t.to(torch.uint8).tolist() == [0, 1, 1, 1]


@pytest.mark.parametrize(
    ("frames", "match"),
    [
        ([], "empty"),
        ([b"\xff\xfe garbage"], "not a UTF-8 JSON header"),
        ([b"[1, 2]"], "JSON object"),
        ([b'{"v": 1}'], "protocol version 1 received, this side speaks 2"),
        ([b"{}"], "protocol version None"),
        ([b'{"v": 1}', b"x" * LIMIT], "exceeds the limit"),
        ([b'{"v": 1}'] + [b""] * 100, "at most 64 arrays"),
        ([b"[" * 100_000], "not a UTF-8 JSON header"),
    ],
    ids=[
        "empty",
        "binary",
        "not-object",
        "version",
        "no-version",
        "oversized",
        "many-frames",
        "deep",
    ],
)
def test_malformed_messages_are_refused(frames, match):
    with pytest.raises(ProtocolError, match=match):
        read_header(check_frames(frames, LIMIT)[0])


BAD_REQUEST_HEADERS = {
    "str-id": {"v": PROTOCOL_VERSION, "id": "7", "op": "read"},
    "bool-id": {"v": PROTOCOL_VERSION, "id": True, "op": "read"},
    "float-id": {"v": PROTOCOL_VERSION, "id": 7.0, "op": "read"},
    "unknown-op": {"v": PROTOCOL_VERSION, "id": 7, "op": "__import__"},
    "extra-field": {"v": PROTOCOL_VERSION, "id": 7, "op": "read", "extra": 1},
    "bad-dtype": {
        "v": PROTOCOL_VERSION,
        "id": 7,
        "op": "read",
        "arrays": [{"dtype": "object", "shape": [1]}],
    },
    "negative-shape": {
        "v": PROTOCOL_VERSION,
        "id": 7,
        "op": "read",
        "arrays": [{"dtype": "float32", "shape": [-1]}],
    },
    "negative-core": {"v": PROTOCOL_VERSION, "id": 7, "op": "read", "core": -1},
}


@pytest.mark.parametrize("header", BAD_REQUEST_HEADERS.values(), ids=BAD_REQUEST_HEADERS.keys())
def test_request_headers_are_validated_strictly(header):
    with pytest.raises(ProtocolError, match="invalid request"):
        validate(Request, header, "request header")


GOOD_REQUEST_HEADERS = [
    {"v": PROTOCOL_VERSION, "id": 7, "op": "hello"},
    {
        "v": PROTOCOL_VERSION,
        "id": 7,
        "op": "matvec",
        "token": "t",
        "core": 0,
        "args": {"rows": None, "cols": [0, 5]},
        "arrays": [{"dtype": "float32", "shape": [2, 5]}],
    },
    {
        "v": PROTOCOL_VERSION,
        "id": 2**40,
        "op": "advance_time",
        "core": 1,
        "args": {"seconds": float("nan")},
    },
]


@pytest.mark.parametrize(
    "header",
    [*GOOD_REQUEST_HEADERS, *BAD_REQUEST_HEADERS.values(), {"v": 2, "id": 7, "op": "hello"}],
)
def test_the_one_pass_header_parse_accepts_exactly_what_the_step_by_step_path_does(header):
    frame = memoryview(to_json(header, inf_nan_mode="constants"))
    try:
        expected = validate(Request, read_header(frame), "request header")
    except ProtocolError:
        expected = None
    got = parse_header(Request, frame)
    assert (got is None) == (expected is None)
    if expected is not None:  # equal field by field (NaN compared as NaN)
        assert repr(got) == repr(expected)
