"""``SimulatedCore.load_state_dict`` on a damaged state: a clear StateError, the core unchanged."""

from __future__ import annotations

import pytest
import torch

import nmhw
from nmhw.errors import ConfigError, StateError


def _without(state: dict, key: str) -> dict:
    return {k: v for k, v in state.items() if k != key}


@pytest.fixture
def saved():
    """A programmed core's state, and a second core that has done other things."""
    source = nmhw.create_core("ideal", seed=1)
    source.program(torch.rand(8, 8))
    source.advance_time(5.0)
    core = nmhw.create_core("ideal", seed=2)
    core.program(torch.rand(4, 4))
    torch.rand(3, generator=core.generator)
    return source.state_dict(), core


DAMAGED = "damaged ideal core state, or one from another nmhw version"


@pytest.mark.parametrize(
    ("damage", "match"),
    [
        (lambda s: _without(s, "seed"), DAMAGED),
        (lambda s: _without(s, "time_s"), DAMAGED),
        (lambda s: _without(s, "stats"), DAMAGED),
        (lambda s: _without(s, "generator"), DAMAGED),
        (lambda s: {**s, "generator": torch.zeros(3, dtype=torch.uint8)}, DAMAGED),
        (lambda s: {**s, "generator": "not a generator state"}, DAMAGED),
        (lambda s: {**s, "stats": 7}, DAMAGED),
        (lambda s: {**s, "seed": "x"}, DAMAGED),
        (lambda s: {**s, "target": None}, "shape"),
        (
            lambda s: {**s, "programmed": s["programmed"].float()},
            "'programmed' must be a torch.bool",
        ),
        (lambda s: {**s, "output_gain": torch.ones(7)}, "output_gain"),
        (lambda s: {**s, "output_gain": torch.zeros(8)}, "output_gain"),
        (lambda s: {**s, "output_gain": torch.full((8,), float("inf"))}, "output_gain"),
        (lambda s: {**s, "output_gain": torch.ones(8, dtype=torch.float64)}, "output_gain"),
        (lambda s: {**s, "time_s": float("inf")}, "time_s"),
        (lambda s: {**s, "time_s": -1.0}, "time_s"),
        (lambda s: {**s, "time_s": 10**400}, "OverflowError"),
        (lambda s: {**s, "seed": 2**64}, "seed"),
        (lambda s: {**s, "seed": 2**63}, "seed"),
        (lambda s: {**s, "seed": -1}, "seed"),
        (lambda s: {**s, "target": torch.full_like(s["target"], float("nan"))}, "'target' holds"),
        (
            lambda s: {**s, "output_gain": torch.full_like(s["output_gain"], 1e-45)},
            "output_gain.*from 1e-06",
        ),
        (
            lambda s: {**s, "output_gain": torch.full_like(s["output_gain"], 3e38)},
            "output_gain.*to 1e\\+06",
        ),
    ],
    ids=[
        "no-seed",
        "no-time",
        "no-stats",
        "no-generator",
        "short-generator",
        "str-generator",
        "int-stats",
        "str-seed",
        "target-not-a-tensor",
        "float-programmed",
        "short-gain",
        "zero-gain",
        "inf-gain",
        "float64-gain",
        "inf-time",
        "negative-time",
        "overflowing-time",
        "seed-2**64",
        "seed-2**63",
        "negative-seed",
        "nan-target",
        "tiny-gain",
        "huge-gain",
    ],
)
def test_a_damaged_state_is_a_state_error_and_changes_nothing(saved, damage, match):
    state, core = saved
    before = core.state_dict()
    with pytest.raises(StateError, match=match):
        core.load_state_dict(damage(state))
    after = core.state_dict()
    assert after["seed"] == before["seed"] and after["time_s"] == before["time_s"]
    assert after["stats"] == before["stats"]
    assert torch.equal(after["generator"], before["generator"])
    assert torch.equal(after["target"], before["target"])


def test_a_good_state_still_loads_exactly(saved):
    state, core = saved
    core.load_state_dict(state)
    after = core.state_dict()
    assert after["seed"] == 1 and after["time_s"] == 5.0 and after["stats"] == state["stats"]
    assert torch.equal(after["generator"], state["generator"])
    assert torch.equal(after["target"], state["target"])


def test_a_state_saved_before_output_gains_loads_with_the_backends_own_range(saved):
    state, core = saved
    core.set_output_gain(3.0)
    core.load_state_dict(_without(state, "output_gain"))
    assert torch.equal(core.output_gain, torch.ones(core.shape[1]))


@pytest.mark.parametrize("seed", [2**64, 2**63, -1, True])
def test_a_core_is_not_created_with_a_seed_its_generators_cannot_take(seed):
    """Before: 2**64 failed inside torch (pcm: at the first matvec), -1 was taken."""
    with pytest.raises(ConfigError, match=r"seed must be an integer in \[0, 2\*\*63\)"):
        nmhw.create_core("ideal", seed=seed)
    assert nmhw.create_core("ideal", seed=2**63 - 1).seed == 2**63 - 1
