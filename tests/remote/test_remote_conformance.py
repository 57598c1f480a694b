"""The conformance kit, run against `remote` cores served (in a thread) from `ideal` and from
`quantized` cores (stochastic: its RNG state must cross the wire exactly)."""

from __future__ import annotations

import itertools

import pytest

from nmhw.testing import CoreConformance

from .conftest import remote, thread_server


class TestRemoteServingIdeal(CoreConformance):
    backend = "remote"
    hosted = "ideal"

    @pytest.fixture
    def served(self):
        # The server's cores carry the randomness (the client's seed does not reseed them): both
        # get one seed, so two cores made in one test are alike, as two local cores of one seed.
        with thread_server(self.hosted, cores=2, same_seed=True) as server:
            yield server

    @pytest.fixture
    def make_core(self, served):
        """Each core made in one test is a distinct hosted core, as each local core would be."""
        index = itertools.count()
        made = []

        def make(seed: int | None = 0):
            core = remote(served, core=next(index))
            made.append(core)
            return core

        yield make
        for core in made:
            core.close()

    def test_describes_itself(self, make_core, served):
        # Replaces the kit's check `describe().backend == core.name`: a remote core describes the
        # core it reaches (here `ideal`), so planners see the real device, not the transport.
        core = make_core()
        assert core.name == "remote"
        assert core.describe() == served.hosted.cores[0].describe()
        assert core.describe().backend == self.hosted
        assert core.shape == (core.describe().rows, core.describe().cols)

    def test_a_remote_core_simulates_nothing(self, make_core):
        """The hosted core holds the state: the client has no targets or generator of its own."""
        core = make_core()
        assert not any(hasattr(core, a) for a in ("target", "programmed", "generator"))


class TestRemoteServingQuantized(TestRemoteServingIdeal):
    hosted = "quantized"
