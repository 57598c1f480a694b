"""The mapping report: per layer its matrix, fragments, their regions and output gains; per core
its use; totals.

One JSON-friendly dict: what ``nmhw deploy --json`` prints, and what it draws as tables.
"""

from __future__ import annotations

from typing import Any

from nmhw.deploy.chip import DeployedChip
from nmhw.deploy.verification import VerifyReport


def mapping_report(chip: DeployedChip, verify: VerifyReport | None = None) -> dict[str, Any]:
    """The report as plain values: ``cores_used``, ``devices_total``, ``layers``, ``cores``,
    ``programmed`` (cells and devices written so far) and, when given, ``verify``."""
    m = chip.mapping
    gains = [core.output_gain for core in chip.cores]
    layers = []
    for plan in m.layers:
        hw = chip.layer(plan.name)
        layers.append(
            {
                "name": plan.name,
                "kind": hw.layer.op,
                "rows": plan.rows,
                "cols": plan.cols,
                "bias_row": hw.layer.bias is not None,
                "weights": plan.cells,
                "devices": sum(f.cells * m.cores[f.core].devices_per_cell for f in plan.fragments),
                "fragments": [
                    {
                        "index": list(f.index),
                        "rows": list(f.rows),
                        "cols": list(f.cols),
                        "core": f.core,
                        "region": {"rows": list(f.core_rows), "cols": list(f.core_cols)},
                        "output_gain": float(gains[f.core][f.col]),
                    }
                    for f in plan.fragments
                ],
            }
        )
    cores = [
        {
            "index": i,
            "backend": d.backend,
            "rows": d.rows,
            "cols": d.cols,
            "cells_used": m.cells_used(i),
            "devices_used": m.cells_used(i) * d.devices_per_cell,
            "utilisation": m.utilisation(i),
        }
        for i, d in enumerate(m.cores)
    ]
    report: dict[str, Any] = {
        "backend": chip.backend,
        "cores_available": len(m.cores),
        "cores_used": m.cores_used,
        "cells_total": m.cells_total,
        "devices_total": m.devices_total,
        "layers": layers,
        "cores": cores,
    }
    stats = chip.stats()
    report["programmed"] = {
        "cells": int(stats["cells_programmed"]),
        "devices": int(stats["devices_programmed"]),
    }
    if verify is not None:
        report["verify"] = verify.model_dump()
    return report
