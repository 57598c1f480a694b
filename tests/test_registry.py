"""The plugin registry: built-ins through the entry points, broken and duplicate plugins."""

from __future__ import annotations

import types

import pytest

import nmhw
from nmhw import MVMCore, SimulatedCore, hookimpl
from nmhw.registry import Registry


def make_core_class(name: str) -> type[MVMCore]:
    class Core(SimulatedCore):
        """A test core."""

        def _program(self, weights, rows, cols, mask):
            return None

        def _read(self, rows, cols):
            return self.target[rows, cols].clone()

        def _matvec(self, x, rows, cols):
            return x @ self.target[rows, cols]

        def _drift_correct(self):
            return None

    Core.name = name
    return Core


def plugin_returning(*classes) -> types.SimpleNamespace:
    @hookimpl
    def nmhw_register_backends():
        return list(classes)

    return types.SimpleNamespace(nmhw_register_backends=nmhw_register_backends)


def test_builtins_register_through_entry_points():
    backends = nmhw.available_backends()
    assert {"ideal", "quantized"} <= set(backends)
    assert backends["ideal"].origin == "built-in"
    assert backends["ideal"].distribution == "nmhw"


def test_create_core_validates_config():
    core = nmhw.create_core("quantized", seed=1, weight_bits=3, rows=8, cols=4)
    assert core.describe().weight_bits == 3 and core.shape == (8, 4)
    with pytest.raises(nmhw.ConfigError, match="weight_bits"):
        nmhw.create_core("quantized", weight_bits=1)
    with pytest.raises(nmhw.ConfigError, match="g_max_uS=25.0: not an option"):
        nmhw.create_core("ideal", g_max_uS=25.0)
    with pytest.raises(nmhw.ConfigError, match="65536 × 65536 core has more than 16,777,216"):
        nmhw.create_core("pcm", rows=65536, cols=65536)  # before: 16 GiB asked per tensor
    assert nmhw.create_core("ideal", rows=1, cols=65536).shape == (1, 65536)


def test_unknown_backend_lists_the_available_ones():
    with pytest.raises(nmhw.BackendNotFoundError, match="available: .*ideal"):
        nmhw.create_core("no-such-backend")


def test_duplicate_names_are_refused_naming_both_plugins():
    with pytest.warns(RuntimeWarning, match="several plugins register a backend named 'twin'"):
        registry = Registry(
            [
                ("first", plugin_returning(make_core_class("twin")), None),
                ("second", plugin_returning(make_core_class("twin")), None),
                ("third", plugin_returning(make_core_class("solo")), None),
            ]
        )
    assert set(registry.backends()) == {"solo"}
    with pytest.raises(nmhw.PluginError, match="plugin first.*plugin second"):
        registry.create_core("twin")


def test_a_broken_plugin_never_hides_the_others():
    @hookimpl
    def nmhw_register_backends():
        raise RuntimeError("boom")

    broken = types.SimpleNamespace(nmhw_register_backends=nmhw_register_backends)
    not_a_core = plugin_returning(object)
    with pytest.warns(RuntimeWarning) as record:
        registry = Registry(
            [
                ("broken", broken, None),
                ("bad-return", not_a_core, None),
                ("good", plugin_returning(make_core_class("fine")), None),
            ]
        )
    messages = " ".join(str(w.message) for w in record)
    assert "'broken' raised" in messages and "boom" in messages
    assert "'bad-return' returned" in messages
    assert set(registry.backends()) == {"fine"}
    assert registry.create_core("fine", rows=4, cols=4).shape == (4, 4)


def test_an_entry_point_that_fails_to_import_is_reported(monkeypatch):
    import importlib.metadata as md

    bad = md.EntryPoint(name="ghost", value="no_such_module_xyz", group="nmhw.backends")
    good = md.EntryPoint(name="ideal", value="backends.ideal", group="nmhw.backends")
    monkeypatch.setattr(md, "entry_points", lambda group: [bad, good])
    with pytest.warns(RuntimeWarning, match="'ghost'.*failed to import"):
        registry = Registry.from_entry_points()
    assert set(registry.backends()) == {"ideal"}


def test_a_saved_file_may_restore_only_options_that_cannot_name_a_place():
    """What ``load_chip`` takes from a chip file: numbers, booleans, fixed choices and the
    torch device, never a place to connect or a file to read."""
    backends = nmhw.available_backends()
    remote = backends["remote"].restorable_options()
    assert {"timeout_s", "retries", "core", "fresh_session", "rows"} <= remote
    assert not remote & {"url", "token", "token_file", "server_public_key_file"}
    assert {"preset", "nu_state_x", "mvm_phases", "device"} <= backends["pcm"].restorable_options()
