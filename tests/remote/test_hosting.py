"""HostedCores persistence: restoring from state_dir, and the files it does not serve."""

from __future__ import annotations

import pytest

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
