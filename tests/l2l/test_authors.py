"""The allow-list unpickler for the authors' released weights: reads them, runs nothing else."""

import functools
import os
import pickle

import numpy as np
import pytest

from l2l.authors import read_authors_weights
from nmhw.errors import StateError


def test_reads_both_released_files_with_their_shapes(authors_checkpoints):
    robot = read_authors_weights(authors_checkpoints / "robot-eprop.pickle")
    assert {k: v.shape for k, v in robot.items()} == {
        "W_in_lsg": (53, 800),
        "W_rec_lsg": (800, 800),
        "W_out_lsg": (800, 250),
        "W_in_trainee": (5, 250),
        "W_rec_trainee": (250, 250),
        "W_out_trainee": (250, 2),
    }
    omniglot = read_authors_weights(authors_checkpoints / "omniglot-maml.pickle")
    assert list(omniglot) == ["kernel1", "kernel2", "kernel3", "kernel4", "kernel5"]
    assert omniglot["kernel2"].shape == (3, 3, 56, 56) and omniglot["kernel5"].shape == (56, 5)
    assert all(v.dtype == np.float32 for v in (*robot.values(), *omniglot.values()))


class _RunsCode:
    def __reduce__(self):
        return (os.system, ("touch SHOULD-NOT-EXIST",))


@pytest.mark.parametrize(
    "payload",
    [
        _RunsCode(),
        {"w": functools.partial(print, initial_value=np.zeros(2))},  # a partial of a callable
        {"w": np.array([object()], dtype=object)},
    ],
)
def test_refuses_anything_off_the_allow_list_in_one_line(tmp_path, payload, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = tmp_path / "hostile.pickle"
    path.write_bytes(pickle.dumps(payload))
    with pytest.raises(StateError, match="refused") as info:
        read_authors_weights(path)
    assert "\n" not in str(info.value)
    assert not (tmp_path / "SHOULD-NOT-EXIST").exists()


def test_truncated_and_missing_files_are_clear_errors(tmp_path):
    with pytest.raises(StateError, match="no such file"):
        read_authors_weights(tmp_path / "absent.pickle")
    (tmp_path / "cut.pickle").write_bytes(pickle.dumps({"a": 1})[:5])
    with pytest.raises(StateError, match="refused"):
        read_authors_weights(tmp_path / "cut.pickle")


def test_many_arrays_share_the_file_size_as_one_bound(tmp_path):
    """Before: each array was bounded alone by 64 MiB, so a 631-byte file built 8 of them (the
    reviewer's); now all of one file's arrays together hold no more than the file's own size
    (the released files' arrays are all in the file)."""
    one = _variable_of_shape(64)  # 256 bytes of array from a file of about 200
    assert 256 > len(one)
    path = tmp_path / "many.pickle"
    path.write_bytes(one)
    with pytest.raises(StateError, match="larger than the file could hold"):
        read_authors_weights(path)


def _variable_of_shape(n: int) -> bytes:
    """A pickle of the released files' form whose array is ``numpy.ndarray((n,), "f4")``,
    called by name: a few hundred bytes asking for ``4 n`` (the auditor's, from 227 bytes)."""

    def name(module, attr):
        return b"c" + module.encode() + b"\n" + attr.encode() + b"\n"

    def text(t):
        return b"X" + len(t).to_bytes(4, "little") + t.encode()

    var = name("tensorflow.python.ops.resource_variable_ops", "ResourceVariable")
    array = name("numpy", "ndarray") + b"J" + n.to_bytes(4, "little") + b"\x85" + text("f4")
    return (
        b"\x80\x02]" + name("functools", "partial") + var + b"\x85R(" + var + b")}"
        + text("name") + text("kernel1") + b"s"
        + text("initial_value") + array + b"\x86Rs"
        + b"Ntba."
    )  # fmt: skip


def test_an_array_called_by_name_is_bounded_by_the_file_size(tmp_path, monkeypatch):
    monkeypatch.setattr("l2l.authors.MAX_FILE_BYTES", 2**16)  # keeps the old code's array small
    path = tmp_path / "bomb.pickle"
    path.write_bytes(_variable_of_shape(2**16))
    with pytest.raises(StateError, match="larger than the file could hold"):
        read_authors_weights(path)
