"""nmhw.io: atomic writes keep the usual file mode without touching the process umask."""

from __future__ import annotations

import os
import signal
import stat
import subprocess
import sys

import pytest

import nmhw
from l2l.training import Checkpointer
from nmhw import io
from nmhw.remote import HostedCores


def test_atomic_write_keeps_the_umask_mode_and_never_sets_the_umask(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "umask", lambda mask: calls.append(mask) or 0)
    path = io.atomic_write_bytes(tmp_path / "sub" / "f.bin", b"data")
    assert calls == []  # a umask set and restored would race with other threads' file creation
    assert path.read_bytes() == b"data"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~io._UMASK


WRITE_THEN_HANG = """
import os, sys, time
from nmhw import io
def hang(fd):
    print("writing", flush=True)
    time.sleep(60)
io.os.fsync = hang
io.save_state({"x": 1}, sys.argv[1])
"""


def kill_during_write(path) -> list:
    """SIGKILL a real process in the middle of ``save_state(..., path)``; the temp files it left."""
    proc = subprocess.Popen(
        [sys.executable, "-c", WRITE_THEN_HANG, str(path)], stdout=subprocess.PIPE, text=True
    )
    try:
        assert proc.stdout.readline() == "writing\n"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    return sorted(path.parent.glob(f".{path.name}.*.tmp"))


def test_orphan_temp_files_are_removed_by_their_owner_at_start(tmp_path):
    (tmp_path / ".checkpoint.pt.abc123.tmp").write_text("half")
    (tmp_path / ".core-0.pt.def456.tmp").write_text("half")
    (tmp_path / ".core-0.pt.keep").write_text("")  # not a temp file of ours: left alone
    Checkpointer(tmp_path / "checkpoint.pt")
    assert HostedCores([nmhw.create_core("ideal")], state_dir=tmp_path).restore() == []
    assert [p.name for p in tmp_path.iterdir()] == [".core-0.pt.keep"]


@pytest.mark.slow
def test_a_write_killed_midway_leaves_a_temp_file_that_the_owner_removes_at_start(tmp_path):
    """Before: `.checkpoint.pt.*.tmp` and `.core-0.pt.*.tmp` stayed for good."""
    checkpoint = tmp_path / "run" / "checkpoint.pt"
    assert len(kill_during_write(checkpoint)) == 1
    Checkpointer(checkpoint)  # a training run starting in that directory
    assert not list(checkpoint.parent.iterdir())

    state_dir = tmp_path / "state"
    assert len(kill_during_write(state_dir / "core-0.pt")) == 1
    (state_dir / ".core-0.pt.keep").write_text("")  # not a temp file of ours: left alone
    assert HostedCores([nmhw.create_core("ideal")], state_dir=state_dir).restore() == []
    assert [p.name for p in state_dir.iterdir()] == [".core-0.pt.keep"]


def test_a_file_torch_would_need_to_unpickle_is_refused_without_torchs_advice(tmp_path):
    import pickle

    import torch

    (tmp_path / "code.pkl").write_bytes(pickle.dumps(os.getcwd))  # a plain pickle of a global
    torch.save({"run": os.getcwd}, tmp_path / "code.pt")  # a torch archive that pickles one
    (tmp_path / "bytes.pt").write_bytes(bytes(range(256)) * 4)
    for name, error, reason in [
        ("code.pkl", nmhw.errors.PickleRefused, "a plain pickle.*never unpickles code"),
        ("code.pt", nmhw.errors.PickleRefused, "pickles objects other than.*never unpickles"),
        ("bytes.pt", nmhw.errors.StateError, "not a torch.save archive"),
    ]:
        with pytest.raises(error, match=reason) as refused:
            io.load_state(tmp_path / name)
        assert "weights_only" not in str(refused.value)


def test_a_flipped_bit_or_a_compressed_member_is_refused_not_loaded(tmp_path):
    """Before: torch loads members without their checksums, so a state file with one flipped
    byte in a tensor restored (and a server served) another weight."""
    import zipfile

    import torch

    io.save_state({"target": torch.linspace(0, 1, 4096)}, tmp_path / "good.pt")
    data = bytearray((tmp_path / "good.pt").read_bytes())
    with zipfile.ZipFile(tmp_path / "good.pt") as archive:
        tensor = max(archive.infolist(), key=lambda i: i.file_size)
    at = data.index(bytes(torch.linspace(0, 1, 4096).numpy().tobytes()[:64]))
    assert tensor.header_offset < at  # inside the tensor's member
    data[at + 2] ^= 0x40
    (tmp_path / "flipped.pt").write_bytes(bytes(data))
    with pytest.raises(nmhw.errors.StateError, match=r"damaged .* fails its checksum"):
        io.load_state(tmp_path / "flipped.pt")
    with (
        zipfile.ZipFile(tmp_path / "good.pt") as src,
        zipfile.ZipFile(tmp_path / "deflated.pt", "w", zipfile.ZIP_DEFLATED) as dst,
    ):
        for item in src.infolist():
            dst.writestr(item.filename, src.read(item))
    with pytest.raises(nmhw.errors.StateError, match="compressed members"):
        io.load_state(tmp_path / "deflated.pt")
    encrypted = bytearray((tmp_path / "good.pt").read_bytes())
    central = encrypted.index(b"PK\x01\x02")  # the first member's central directory entry
    encrypted[central + 8] |= 1  # its "encrypted" flag: before, testzip's RuntimeError
    (tmp_path / "encrypted.pt").write_bytes(bytes(encrypted))
    with pytest.raises(nmhw.errors.StateError, match="damaged .*encrypted"):
        io.load_state(tmp_path / "encrypted.pt")
    assert torch.equal(io.load_state(tmp_path / "good.pt")["target"], torch.linspace(0, 1, 4096))
