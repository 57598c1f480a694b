"""nmhw.io: atomic writes keep the usual file mode without touching the process umask."""

from __future__ import annotations

import os
import stat

from nmhw import io


def test_atomic_write_keeps_the_umask_mode_and_never_sets_the_umask(tmp_path, monkeypatch):
    calls = []
    monkeypatch.setattr(os, "umask", lambda mask: calls.append(mask) or 0)
    path = io.atomic_write_bytes(tmp_path / "sub" / "f.bin", b"data")
    assert calls == []  # a umask set and restored would race with other threads' file creation
    assert path.read_bytes() == b"data"
    assert stat.S_IMODE(path.stat().st_mode) == 0o666 & ~io._UMASK

