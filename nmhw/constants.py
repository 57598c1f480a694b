"""Hardware numbers that several modules need, named once (SPEC §1), and the range of seeds."""

CORE_ROWS = 256
"""Wordlines (inputs) of one crossbar core."""

CORE_COLS = 256
"""Bitlines (outputs) of one crossbar core."""

DEFAULT_CORES = 2
"""Cores on the study's chip."""

DEVICES_PER_CELL = 4
"""A 4R8T unit cell holds four PCM devices (two per polarity); the study counts all four
whenever a cell is (re-)programmed."""

SEED_LIMIT = 2**63
"""Seeds are integers from 0 to ``SEED_LIMIT - 1``: numpy's ``SeedSequence`` takes no negative
ones and torch's generators no more than 64 signed bits."""
