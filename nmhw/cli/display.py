"""How ``nmhw deploy`` draws the deployment stack's data with rich: its progress events as
progress bars on stderr, its mapping report as tables (``nmhw.deploy`` itself draws nothing).
"""

from __future__ import annotations

from types import TracebackType
from typing import Any

from rich.console import Console
from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn
from rich.table import Table

from nmhw.deploy.progress import Phase, ProgressEvent

PHASES: dict[Phase, tuple[str, str]] = {
    "program": ("programming", "programmed"),
    "output_gains": ("calibrating output gains", "calibrating output gains"),
}
"""Each phase's description while it runs and once finished."""


class ProgressBars:
    """An ``on_progress`` callback that draws a bar per phase; as a context manager, it stops
    the bar drawn last however the deployment ends."""

    def __init__(self, console: Console | None = None) -> None:
        self._console = console or Console(stderr=True)
        self._bar: Progress | None = None
        self._phase: Phase | None = None

    def __call__(self, event: ProgressEvent) -> None:
        running, finished = PHASES[event.phase]
        if event.phase != self._phase:
            self.close()
            self._bar = Progress(
                TextColumn("{task.description}"),
                BarColumn(),
                MofNCompleteColumn(),
                TextColumn(event.unit),
                TimeElapsedColumn(),
                console=self._console,
            )
            self._bar.start()
            self._task = self._bar.add_task(running, total=event.total)
            self._phase = event.phase
        if event.finished:
            description = finished
        else:
            description = f"{running} {event.layer}" if event.layer else running
        self._bar.update(
            self._task, description=description, completed=event.done, total=event.total
        )
        if event.finished:
            self.close()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.stop()
        self._bar, self._phase = None, None

    def __enter__(self) -> ProgressBars:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        traceback: TracebackType | None,
    ) -> None:
        self.close()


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
        f"{report['cores_used']} of {report['cores_available']} cores = "
        f"{report['devices_total']:,} devices"
    )
    programmed = report["programmed"]
    console.print(f"programmed: {programmed['cells']:,} cells, {programmed['devices']:,} devices")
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
