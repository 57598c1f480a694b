"""The split of the contract from its simulation: what ``MVMCore`` asks of every core, and what
``SimulatedCore`` does with a backend's description."""

from __future__ import annotations

import pytest
import torch

import nmhw
from nmhw import CoreDescription, MVMCore, SimulatedCore


class PairCore(SimulatedCore):
    """An exact core whose cells hold two devices each."""

    name = "pair"
    state_tensors = ("weights",)

    def __init__(self, config=None, *, seed=None):
        super().__init__(config, seed=seed)
        self.weights = torch.zeros(self.shape)

    def describe(self):
        return self.make_description(devices_per_cell=2)

    def _program(self, weights, rows, cols, mask):
        self.weights[rows, cols] = torch.where(mask, weights, self.weights[rows, cols])

    def _read(self, rows, cols):
        return self.weights[rows, cols].clone()

    def _matvec(self, x, rows, cols):
        return x @ self.weights[rows, cols]

    def _drift_correct(self):
        pass


def test_program_counts_the_devices_per_cell_of_the_description():
    core = PairCore(nmhw.CoreConfig(rows=8, cols=4), seed=0)
    report = core.program(torch.ones(3, 2))
    assert (report.cells_programmed, report.devices_programmed) == (6, 12)
    assert core.stats["devices_programmed"] == 12
    assert core.describe().devices == 8 * 4 * 2


def test_a_simulated_core_is_described_as_exact_and_drift_free_unless_it_says_otherwise():
    d = nmhw.create_core("ideal", rows=8, cols=4).describe()
    assert d == CoreDescription(backend="ideal", rows=8, cols=4)
    assert d.exact and not d.drifts and d.devices_per_cell == 4
    pcm = nmhw.create_core("pcm", rows=8, cols=4).describe()
    assert not pcm.exact and pcm.drifts
    assert not nmhw.create_core("quantized", weight_bits=3, rows=8, cols=4).describe().exact


def test_the_interface_leaves_every_operation_to_its_implementations():
    """All but the two written with the others (``matvec_many``, ``matvec_at_gains``) and
    ``close`` (a no-op) are abstract: the interface simulates nothing."""
    assert MVMCore.__abstractmethods__ == {
        "describe",
        "time_s",
        "stats",
        "program",
        "read",
        "matvec",
        "set_output_gain",
        "output_gain",
        "drift_correct",
        "advance_time",
        "state_dict",
        "load_state_dict",
    }
    with pytest.raises(TypeError, match="abstract"):
        MVMCore()


def test_a_core_of_the_wrong_config_is_refused():
    with pytest.raises(TypeError, match="PairCore needs a CoreConfig, got str"):
        PairCore("rows=8")
