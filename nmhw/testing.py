"""The conformance kit: checks every ``MVMCore`` backend must pass.

A third-party author runs them from their own pytest suite with one class::

    from nmhw.testing import CoreConformance

    class TestMyBackend(CoreConformance):
        backend = "mybackend"          # the name your plugin registers

Override ``core_config`` (keyword arguments for ``create_core``) or the tolerance
``matvec_rtol`` where needed. Exact cores (``describe().exact``: no finite weight/input/output
bits) are held to float precision; others to a relative error bound. Every check goes through
the ``MVMCore`` interface, except those named ``test_simulated_…``: they check what
``SimulatedCore`` promises its subclasses, and skip a core that is not one (a proxy).
"""

from __future__ import annotations

from collections.abc import Mapping
from typing import Any, ClassVar

import pytest
import torch

from nmhw.core import MVMCore
from nmhw.errors import CoreInputError
from nmhw.io import load_state, save_state
from nmhw.metrics import relative_error
from nmhw.registry import create_core
from nmhw.simulated import STATE_FORMAT, SimulatedCore

EXACT_RTOL = 1e-5
APPROX_RTOL = 0.3


def same_state(a: Any, b: Any) -> bool:
    """Whether two core states (nested dicts, lists, tensors, plain values) are equal exactly."""
    if isinstance(a, torch.Tensor):
        return (
            isinstance(b, torch.Tensor)
            and (a.dtype, a.shape) == (b.dtype, b.shape)
            and torch.equal(a, b)
        )
    if isinstance(a, Mapping):
        return (
            isinstance(b, Mapping)
            and a.keys() == b.keys()
            and all(same_state(a[k], b[k]) for k in a)
        )
    if isinstance(a, (list, tuple)):
        return (
            isinstance(b, (list, tuple))
            and len(a) == len(b)
            and all(same_state(x, y) for x, y in zip(a, b, strict=True))
        )
    return a == b


class CoreConformance:
    """Behaviour shared by all cores; subclass and set ``backend``."""

    backend: ClassVar[str] = ""
    core_config: ClassVar[dict[str, Any]] = {}
    matvec_rtol: ClassVar[float | None] = None
    block_shape: ClassVar[tuple[int, int]] = (40, 24)

    # -------------------------------------------------------------- fixtures
    @pytest.fixture
    def backend_name(self) -> str:
        if not self.backend:
            pytest.fail("set the class attribute 'backend' to the backend's registered name")
        return self.backend

    @pytest.fixture
    def backend_config(self) -> dict[str, Any]:
        return dict(self.core_config)

    @pytest.fixture
    def make_core(self, backend_name, backend_config):
        def make(seed: int | None = 0) -> MVMCore:
            return create_core(backend_name, seed=seed, **backend_config)

        return make

    def rtol(self, core: MVMCore) -> float:
        if self.matvec_rtol is not None:
            return self.matvec_rtol
        return EXACT_RTOL if core.describe().exact else APPROX_RTOL

    @staticmethod
    def weights(shape: tuple[int, int], seed: int = 1) -> torch.Tensor:
        g = torch.Generator().manual_seed(seed)
        return torch.rand(shape, generator=g) * 2 - 1

    # -------------------------------------------------------------- description
    def test_describes_itself(self, make_core, backend_name):
        core = make_core()
        d = core.describe()
        assert core.name == backend_name
        # A proxy core (e.g. ``remote``) describes the device it reaches, so ``d.backend`` may
        # name another backend; it must name one.
        assert isinstance(d.backend, str) and d.backend
        assert (d.rows, d.cols) == core.shape
        assert d.devices == d.rows * d.cols * d.devices_per_cell

    # -------------------------------------------------------------- shapes and values
    def test_program_read_matvec_full_array(self, make_core):
        core = make_core()
        w = self.weights(core.shape)
        report = core.program(w)
        assert report.cells_programmed == w.numel()
        read = core.read()
        assert read.shape == w.shape and read.dtype == torch.float32
        assert relative_error(read, w) <= self.rtol(core)
        x = self.weights((16, core.shape[0]), seed=2)
        y = core.matvec(x)
        assert y.shape == (16, core.shape[1])
        assert relative_error(y, x @ w) <= self.rtol(core)
        y1 = core.matvec(x[0])
        assert y1.shape == (core.shape[1],)

    def test_matvec_many_is_matvec_in_a_loop(self, make_core):
        """The same results, in order, for batches of any size, one vector and a numpy batch."""
        w = self.weights(self.block_shape)
        r, c = self.block_shape
        xs = [self.weights((n, r), seed=20 + n) for n in (1, 5, 33)]
        xs += [self.weights((r,), seed=9), self.weights((3, r), seed=10).numpy()]
        cores = make_core(seed=11), make_core(seed=11)
        for core in cores:
            core.program(w)
        region = {"rows": (0, r), "cols": (0, c)}
        many = cores[0].matvec_many(iter(xs), **region)
        looped = [cores[1].matvec(x, **region) for x in xs]
        assert len(many) == len(xs)
        for got, want in zip(many, looped, strict=True):
            assert got.shape == want.shape and torch.equal(got, want)

    def test_matvec_at_gains_gives_one_result_per_gain_and_keeps_the_gains(self, make_core):
        """What output calibration measures: a matvec per gain, the columns' gains unchanged."""
        w = self.weights(self.block_shape)
        r, c = self.block_shape
        x = self.weights((6, r), seed=12)
        core = make_core(seed=13)
        core.program(w)
        core.set_output_gain(2.0, cols=(0, 1))
        before = core.output_gain
        ys = core.matvec_at_gains(x, [0.5, 1.0, 4.0], rows=(0, r), cols=(0, c))
        assert len(ys) == 3 and all(y.shape == (6, c) for y in ys)
        assert torch.equal(core.output_gain, before)
        assert relative_error(ys[1], x @ w) <= self.rtol(core)  # gain 1: the backend's range
        per_column = core.matvec_at_gains(x, [torch.ones(c)], rows=(0, r), cols=(0, c))
        assert relative_error(per_column[0], x @ w) <= self.rtol(core)
        for bad in (0.0, float("nan"), torch.ones(c + 1)):  # refused as set_output_gain does
            with pytest.raises(CoreInputError):
                core.matvec_at_gains(x, [bad], rows=(0, r), cols=(0, c))
        assert torch.equal(core.output_gain, before)

    def test_output_gain_is_checked_and_kept_in_the_state(self, make_core, tmp_path):
        core = make_core(seed=3)
        w = self.weights(core.shape)
        core.program(w)
        cols = core.shape[1]
        before = core.state_dict()
        bad_gains = (0.0, -1.0, float("nan"), 1e-45, 3e38, torch.ones(cols + 1), torch.ones(2, 2))
        for bad in (*bad_gains, "2", True):
            with pytest.raises(CoreInputError):
                core.set_output_gain(bad)
        assert same_state(core.state_dict(), before)
        assert torch.equal(core.output_gain, torch.ones(cols))
        core.set_output_gain(2.0, cols=(0, 4))
        core.set_output_gain(torch.full((cols - 4,), 1.5), cols=slice(4, None))
        want = torch.cat([torch.full((4,), 2.0), torch.full((cols - 4,), 1.5)])
        assert torch.equal(core.output_gain, want)
        core.program(self.weights(core.shape, seed=6))  # re-programming keeps it
        assert torch.equal(core.output_gain, want)
        restored = make_core(seed=4)
        restored.load_state_dict(load_state(save_state(core.state_dict(), tmp_path / "core.pt")))
        assert torch.equal(restored.output_gain, want)
        if core.describe().output_bits is None:  # exact outputs: the gain changes nothing
            x = self.weights((8, core.shape[0]), seed=5)
            assert relative_error(
                core.matvec(x), x @ self.weights(core.shape, seed=6)
            ) <= self.rtol(core)

    def test_regions_are_independent(self, make_core):
        core = make_core()
        r, c = self.block_shape
        row, col = core.shape[0] - r, core.shape[1] - c
        w = self.weights((r, c))
        core.program(w, row=row, col=col)
        rows, cols = (row, row + r), slice(col, col + c)
        assert relative_error(core.read(rows=rows, cols=cols), w) <= self.rtol(core)
        x = self.weights((8, r), seed=3)
        assert relative_error(core.matvec(x, rows=rows, cols=cols), x @ w) <= self.rtol(core)
        untouched = core.read(rows=(0, row), cols=(0, col))
        assert float(untouched.abs().max()) <= 0.05 * float(w.abs().max()) + 1e-6
        other = self.weights((r, c), seed=4)
        core.program(other, row=0, col=0)
        assert relative_error(core.read(rows=rows, cols=cols), w) <= self.rtol(core)

    # -------------------------------------------------------------- validation
    @pytest.mark.parametrize(
        "bad",
        [
            torch.full((4, 4), float("nan")),
            torch.full((4, 4), float("inf")),
            torch.full((4, 4), 1e20),  # finite, but its square is not in float32
            torch.zeros(4),
            torch.zeros(2, 3, 4),
            torch.zeros((0, 4)),
            torch.zeros((4, 4), dtype=torch.bool),
            torch.zeros((4, 4), dtype=torch.complex64),
            [[1.0, 2.0]],
        ],
        ids=["nan", "inf", "huge", "1d", "3d", "empty", "bool", "complex", "list"],
    )
    def test_program_rejects_bad_weights_without_changing_state(self, make_core, bad):
        core = make_core()
        w = self.weights(self.block_shape)
        core.program(w)
        before = core.state_dict()
        with pytest.raises(CoreInputError):
            core.program(bad)
        assert same_state(core.state_dict(), before)

    def test_rejects_bad_regions_and_inputs(self, make_core):
        core = make_core()
        rows, cols = core.shape
        with pytest.raises(CoreInputError, match="outside"):
            core.program(torch.zeros(4, 4), row=rows - 2)
        with pytest.raises(CoreInputError, match="outside"):
            core.program(torch.zeros(4, 4), col=-1)
        with pytest.raises(CoreInputError):
            core.read(rows=(5, 5))
        with pytest.raises(CoreInputError):
            core.read(cols=slice(0, cols, 2))
        with pytest.raises(CoreInputError, match="shape"):
            core.matvec(torch.zeros(3, rows + 1))
        with pytest.raises(CoreInputError, match="NaN"):
            core.matvec(torch.full((3, rows), float("nan")))
        with pytest.raises(CoreInputError, match="magnitude above"):
            core.matvec(torch.full((3, rows), 1e20))
        with pytest.raises(CoreInputError):
            core.advance_time(-1.0)
        with pytest.raises(CoreInputError):
            core.advance_time(float("nan"))

    # -------------------------------------------------------------- determinism and state
    def _exercise(self, core: MVMCore) -> list[torch.Tensor]:
        core.program(self.weights(self.block_shape), row=3, col=5)
        core.advance_time(60.0)
        x = self.weights((4, self.block_shape[0]), seed=7)
        region = {"rows": (3, 3 + self.block_shape[0]), "cols": (5, 5 + self.block_shape[1])}
        return [core.read(**region), core.matvec(x, **region)]

    def test_deterministic_under_a_seed(self, make_core):
        a, b = self._exercise(make_core(seed=123)), self._exercise(make_core(seed=123))
        for ta, tb in zip(a, b, strict=True):
            assert torch.equal(ta, tb)

    def test_state_round_trip_is_exact(self, make_core, tmp_path):
        core = make_core(seed=5)
        self._exercise(core)
        path = save_state(core.state_dict(), tmp_path / "core.pt")
        restored = make_core(seed=999)
        restored.load_state_dict(load_state(path))
        assert restored.time_s == core.time_s
        assert restored.stats == core.stats
        for ta, tb in zip(self._exercise(core), self._exercise(restored), strict=True):
            assert torch.equal(ta, tb)

    # -------------------------------------------------------------- accounting
    def test_stats_accounting(self, make_core):
        core = make_core()
        per_cell = core.describe().devices_per_cell
        r, c = self.block_shape
        w = self.weights((r, c))
        report = core.program(w)
        assert (report.cells_programmed, report.devices_programmed) == (r * c, per_cell * r * c)
        again = core.program(w)
        assert again.cells_programmed == 0 and again.devices_programmed == 0
        changed = w.clone()
        changed[0, 0] += 0.5
        changed[1, 2] -= 0.5
        changed[r - 1, c - 1] = 0.25
        deterministic = torch.equal(core.read(), core.read())
        before = core.read()
        report = core.program(changed)
        assert report.cells_programmed == 3 and report.devices_programmed == 3 * per_cell
        if deterministic:
            after = core.read()
            diff = (after != before).nonzero().tolist()
            assert set(map(tuple, diff)) <= {(0, 0), (1, 2), (r - 1, c - 1)}
        full = core.program(changed, only_changed=False)
        assert full.cells_programmed == r * c
        stats = core.stats
        assert stats["cells_programmed"] == 2 * r * c + 3
        assert stats["devices_programmed"] == per_cell * stats["cells_programmed"]
        core.matvec(torch.zeros(7, core.shape[0]))
        core.matvec(torch.zeros(core.shape[0]))
        assert core.stats["mvms"] == stats["mvms"] + 8

    def test_the_clock_stays_finite(self, make_core):
        """Any finite age is legal: outputs stay finite, and a total past the largest float is
        refused with the clock unchanged."""
        core = make_core()
        core.program(self.weights(core.shape))
        core.advance_time(1e308)
        with pytest.raises(CoreInputError, match="largest finite"):
            core.advance_time(1e308)
        assert core.time_s == 1e308
        x = self.weights((8, core.shape[0]), seed=8)
        assert bool(torch.isfinite(core.matvec(x)).all())
        assert bool(torch.isfinite(core.read()).all())
        core.drift_correct()
        assert bool(torch.isfinite(core.matvec(x)).all())

    def test_time_and_drift_correction(self, make_core):
        core = make_core()
        w = self.weights(core.shape)
        core.program(w)
        core.advance_time(3600.0)
        assert core.time_s == 3600.0
        core.drift_correct()
        assert core.stats["drift_corrections"] == 1
        x = self.weights((32, core.shape[0]), seed=8)
        assert relative_error(core.matvec(x), x @ w) <= self.rtol(core)
        if not core.describe().drifts and core.describe().exact:
            assert torch.equal(core.read(), w)

    def test_with_a_core_closes_it(self, make_core):
        """``with`` a core closes it on the way out; a second close is harmless."""
        core = make_core()
        closed, close = [], core.close
        core.close = lambda: (closed.append(True), close())
        with core as entered:
            assert entered is core
        assert closed == [True]
        core.close()

    # -------------------------------------------------------------- SimulatedCore's promises
    @pytest.fixture
    def make_simulated(self, make_core):
        def make(seed: int | None = 0) -> SimulatedCore:
            core = make_core(seed=seed)
            if not isinstance(core, SimulatedCore):
                pytest.skip(f"{type(core).__name__} is not a SimulatedCore")
            return core

        return make

    def test_simulated_core_keeps_the_targets_asked_for(self, make_simulated):
        """``target`` holds the weights last asked for (what a drift correction aims at), also
        where a later block overlaps, and ``programmed`` the cells ever written."""
        core = make_simulated()
        r, c = self.block_shape
        w, other = self.weights((r, c)), self.weights((r, c), seed=2)
        core.program(w, row=1, col=2)
        core.program(other, row=0, col=0)
        want = torch.zeros(core.shape)
        want[1 : 1 + r, 2 : 2 + c] = w
        want[:r, :c] = other
        assert torch.equal(core.target.cpu(), want)
        written = torch.zeros(core.shape, dtype=torch.bool)
        written[1 : 1 + r, 2 : 2 + c] = written[:r, :c] = True
        assert torch.equal(core.programmed.cpu(), written)

    def test_simulated_state_holds_what_the_base_keeps(self, make_simulated):
        core = make_simulated(seed=7)
        self._exercise(core)
        core.set_output_gain(2.0, cols=(0, 3))
        state = core.state_dict()
        assert (state["format"], state["backend"], state["seed"]) == (STATE_FORMAT, core.name, 7)
        assert state["config"] == core.config.model_dump(mode="json")
        assert (state["time_s"], state["stats"]) == (core.time_s, core.stats)
        assert torch.equal(state["generator"], core.generator.get_state())
        assert torch.equal(state["target"], core.target.cpu())
        assert torch.equal(state["programmed"], core.programmed.cpu())
        assert torch.equal(state["output_gain"], core.output_gain.cpu())
        assert sorted(state["tensors"]) == sorted(core.state_tensors)
