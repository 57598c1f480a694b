"""Program one 256 × 256 core on every local backend and compare its MVMs with exact ones.

python examples/quickstart.py [--seed 0]
"""

from __future__ import annotations

import argparse

import torch
from rich.console import Console
from rich.table import Table

import nmhw
from nmhw.metrics import relative_error
from nmhw.registry import local_backends


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args()
    g = torch.Generator().manual_seed(args.seed)
    w = torch.rand(256, 256, generator=g) * 2 - 1
    x = torch.rand(100, 256, generator=g) * 2 - 1
    table = Table(title=f"256 × 256 weights and 100 inputs uniform in [-1, 1], seed {args.seed}")
    for column in (
        "backend",
        "MVM rel. error",
        "after 1 day",
        "after drift_correct()",
        "devices programmed",
    ):
        table.add_column(column, justify="right")
    for name in local_backends():
        core = nmhw.create_core(name, seed=args.seed)
        report = core.program(w)
        fresh = relative_error(core.matvec(x), x @ w)
        core.advance_time(86_400)
        aged = relative_error(core.matvec(x), x @ w)
        core.drift_correct()
        corrected = relative_error(core.matvec(x), x @ w)
        table.add_row(
            name,
            f"{fresh:.2%}",
            f"{aged:.2%}",
            f"{corrected:.2%}",
            f"{report.devices_programmed:,}",
        )
    Console().print(table)


if __name__ == "__main__":
    main()
