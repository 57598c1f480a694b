"""Learning on an aged chip: the chip's age as an evaluation option, and the report over ages.

A chip is programmed once and then used for months while its conductances drift. ``l2l maml
evaluate`` and ``l2l eprop evaluate`` take ``--drift-s`` (``DeployedChip.age``); ``l2l drift
report`` runs both over :data:`AGES_S`, with and without the drift correction.
"""

from __future__ import annotations

import argparse

AGES_S: dict[str, float] = {
    "0": 0.0,
    "1 min": 60.0,
    "1 h": 3600.0,
    "1 day": 86400.0,
    "1 month": 30 * 86400.0,
    "1 year": 365 * 86400.0,
}
"""The chip ages of the report, by label."""


def add_age_options(parser: argparse.ArgumentParser) -> None:
    """``--drift-s`` and ``--no-drift-correct`` (dest ``drift_s``, ``drift_correct``)."""
    parser.add_argument(
        "--drift-s",
        type=float,
        default=0.0,
        help="let the deployed chip age this many seconds before learning (0)",
    )
    parser.add_argument(
        "--no-drift-correct",
        dest="drift_correct",
        action="store_false",
        help="do not drift-correct the aged chip",
    )
