"""HostedCores persistence: restoring from state_dir, and the files it does not serve."""

from __future__ import annotations

import re
import shutil

import pytest
import torch

import nmhw
from nmhw.errors import StateError
from nmhw.io import save_state
from nmhw.remote import HostedCores, hosting


def hosted(n: int, state_dir) -> HostedCores:
    return HostedCores([nmhw.create_core("ideal", seed=i) for i in range(n)], state_dir=state_dir)


def test_files_of_cores_not_served_are_named_by_index_not_text_order(tmp_path, monkeypatch):
    # Recorded at the logger: the CLI tests' configure_logging stops nmhw records reaching caplog.
    warnings = []
    monkeypatch.setattr(hosting.log, "warning", lambda event, **kw: warnings.append((event, kw)))
    state = nmhw.create_core("ideal", seed=0).state_dict()
    for i in (0, 1, 2, 11):
        save_state(state, tmp_path / f"core-{i}.pt")
    (tmp_path / "core-backup.pt").write_bytes(b"")  # not a core's file: neither restored nor named
    assert hosted(3, tmp_path).restore() == [0, 1, 2]
    assert warnings == [("state_files_not_served", {"files": [str(tmp_path / "core-11.pt")]})]


def test_a_damaged_state_file_is_a_state_error_on_restore(tmp_path):
    state = nmhw.create_core("ideal", seed=0).state_dict()
    del state["generator"]
    save_state(state, tmp_path / "core-0.pt")
    with pytest.raises(StateError, match="cannot restore core 0 .*damaged ideal core state"):
        hosted(1, tmp_path).restore()


@pytest.mark.parametrize("damage", ["truncated", "directory", "dangling link"])
def test_an_unreadable_state_file_says_to_move_it_not_to_serve_another_backend(tmp_path, damage):
    """Before: a truncated file was told to serve the backend it was saved with; core 1's file
    as a directory read "no such file"; a dangling link started core 1 fresh without a word."""
    good = nmhw.create_core("ideal", seed=0).state_dict()
    save_state(good, tmp_path / "core-0.pt")
    path = tmp_path / "core-1.pt"
    if damage == "truncated":
        save_state(good, path)
        path.write_bytes(path.read_bytes()[:-100])
    elif damage == "directory":
        path.mkdir()
    else:
        path.symlink_to(tmp_path / "gone.pt")
    (tmp_path / ".core-1.pt.abc.tmp").mkdir()  # before: IsADirectoryError from the orphan sweep
    with pytest.raises(
        StateError, match=r"cannot restore core 1: .*core-1.pt: .*move it aside"
    ) as e:
        hosted(2, tmp_path).restore()
    assert "Serve the backend" not in str(e.value)
    assert (tmp_path / ".core-1.pt.abc.tmp").is_dir()  # not ours: left alone


def test_a_session_starts_a_fresh_core_of_the_same_config_and_persists_it(tmp_path):
    import torch

    from nmhw.errors import CoreInputError
    from nmhw.remote.errors import ProtocolError

    core = nmhw.create_core("quantized", seed=1, weight_bits=3)
    core.program(torch.ones(4, 4))
    hosted = HostedCores([core], state_dir=tmp_path)
    hosted.start_session(0, 7)
    fresh = hosted.cores[0]
    assert fresh is not core and fresh.seed == 7 and fresh.config == core.config
    assert fresh.stats["cells_programmed"] == 0 and not bool(fresh.programmed.any())
    assert (tmp_path / "core-0.pt").is_file()
    with pytest.raises(CoreInputError, match="does not exist"):
        hosted.start_session(3, 7)
    with pytest.raises(ProtocolError, match="index of a core"):
        hosted.start_session(None, 7)


def test_a_state_file_whose_clock_overflows_is_a_state_error_on_restore(tmp_path):
    """Before: an OverflowError traceback stopped `nmhw serve` at start."""
    state = nmhw.create_core("ideal", seed=0).state_dict()
    state["time_s"] = 10**400
    save_state(state, tmp_path / "core-0.pt")
    with pytest.raises(StateError, match="cannot restore core 0 .*OverflowError"):
        hosted(1, tmp_path).restore()


def test_a_state_dir_that_is_a_file_is_refused_before_serving(tmp_path):
    """Before: the server started; its first program was applied in memory, then failed as an
    internal error (FileExistsError) and was never saved."""
    path = tmp_path / "state"
    path.write_text("")
    with pytest.raises(StateError, match=re.escape(f"{path} is not a writable directory")):
        hosted(1, path)


def test_a_failed_save_undoes_the_change_and_names_the_directory(tmp_path):
    state_dir = tmp_path / "state"
    cores = hosted(1, state_dir)
    w = torch.rand(4, 4)
    cores.execute("program", 0, {}, [w])
    shutil.rmtree(state_dir)
    state_dir.write_text("")  # the directory went away while serving, a file took its place
    failed = re.escape(f"cannot save core 0's state in {state_dir}") + ".*the change was undone"
    with pytest.raises(StateError, match=failed):
        cores.execute("program", 0, {"row": 4}, [torch.ones(4, 4)])
    assert torch.equal(cores.cores[0].read(rows=(0, 8), cols=(0, 4)), torch.cat([w, 0 * w]))
    assert cores.cores[0].stats["program_calls"] == 1
    old = cores.cores[0]
    with pytest.raises(StateError, match=failed):
        cores.start_session(0, 9)
    assert cores.cores[0] is old
    state_dir.unlink()  # writable again: the next change is saved
    cores.execute("program", 0, {"row": 4}, [torch.ones(4, 4)])
    restarted = hosted(1, state_dir)
    assert restarted.restore() == [0]
    assert torch.equal(restarted.cores[0].read(rows=(4, 8), cols=(0, 4)), torch.ones(4, 4))


def test_an_operation_waiting_for_a_core_runs_on_the_core_served_when_it_gets_the_lock():
    """Before: execute read the core before taking its lock, so an operation queued behind a
    session's start ran on the core the session had just replaced, and was acknowledged."""
    import threading
    import time

    hosted = HostedCores([nmhw.create_core("ideal", seed=1)])
    with hosted.locks[0]:  # as start_session holds it while it replaces the core
        advance = threading.Thread(
            target=hosted.execute, args=("advance_time", 0, {"seconds": 5.0}, [])
        )
        advance.start()
        time.sleep(0.1)  # the operation is waiting for the lock
        replaced = hosted.cores[0]
        hosted.cores[0] = nmhw.create_core("ideal", seed=7)
    advance.join()
    assert hosted.cores[0].time_s == 5.0 and replaced.time_s == 0.0
