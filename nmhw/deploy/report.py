"""The mapping report: per layer its matrix, fragments, their regions and output gains; per core
its use; totals.

One JSON-friendly dict (what ``nmhw deploy --json`` prints) and a rich rendering of it.
"""

from __future__ import annotations

from typing import Any

from rich.console import Console
from rich.table import Table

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


def print_report(report: dict[str, Any], console: Console | None = None) -> None:
    """Render :func:`mapping_report` as tables."""
    console = console or Console()
    layers = Table(title=f"mapping onto {report['cores_available']} {report['backend']} core(s)")
    layers.add_column("layer", no_wrap=True)
    layers.add_column("matrix")
    layers.add_column("fragment: rows × cols", justify="right")
    layers.add_column("core", justify="right")
    layers.add_column("region: rows × cols", justify="right")
    layers.add_column("output gain", justify="right")
    for layer in report["layers"]:
        bias = " +bias" if layer["bias_row"] else ""
        for k, f in enumerate(layer["fragments"]):
            layers.add_row(
                layer["name"] if k == 0 else "",
                f"{layer['kind']} {layer['rows']}×{layer['cols']}{bias}" if k == 0 else "",
                "{}:{} × {}:{}".format(*f["rows"], *f["cols"]),
                str(f["core"]),
                "{}:{} × {}:{}".format(*f["region"]["rows"], *f["region"]["cols"]),
                f"{f['output_gain']:g}",
                end_section=k == len(layer["fragments"]) - 1,
            )
    console.print(layers)
    cores = Table(title="cores")
    for col in ("core", "backend", "shape", "cells used", "devices used", "utilisation"):
        cores.add_column(col, justify="left" if col in ("backend",) else "right")
    for c in report["cores"]:
        cores.add_row(
            str(c["index"]),
            c["backend"],
            f"{c['rows']}×{c['cols']}",
            f"{c['cells_used']:,}",
            f"{c['devices_used']:,}",
            f"{100 * c['utilisation']:.1f} %",
        )
    console.print(cores)
    console.print(
        f"total: {len(report['layers'])} layers, {report['cells_total']:,} weights on "
        f"{report['cores_used']} of {report['cores_available']} cores = {report['devices_total']:,} devices"
    )
    console.print(
        f"programmed: {report['programmed']['cells']:,} cells, {report['programmed']['devices']:,} devices"
    )
    if "verify" in report:
        v = report["verify"]
        table = Table(title=f"verify: hardware vs software on {v['batch']} inputs")
        for col in ("where", "max abs error", "relative error"):
            table.add_column(col, justify="left" if col == "where" else "right")
        for name, e in v["layers"].items():
            table.add_row(name, f"{e['max_abs_error']:.3g}", f"{e['relative_error']:.3g}")
        table.add_row(
            "output", f"{v['max_abs_error']:.3g}", f"{v['relative_error']:.3g}", style="bold"
        )
        console.print(table)
