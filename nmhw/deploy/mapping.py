"""Mapping: fragment weight matrices into crossbar-sized pieces and place them onto cores.

A pure function of matrix shapes and the cores' :class:`~nmhw.core.CoreDescription`\\ s — no
tensors, no devices — so a plan can be printed, tested and saved before anything is programmed.

* **Fragmenting**: a matrix larger than a core in either dimension is cut into the fewest
  row × column blocks that fit, of balanced sizes (505 rows → 253 + 252), as aihwkit splits
  tiles. At run time the partial results are summed over row blocks and concatenated over
  column blocks.
* **Placing**: fragments, tallest first, are packed into column stripes of each core (a stripe
  is as wide as the fragment that opened it; later fragments stack below in it or open the
  next stripe to the right). Fragment *k* of a layer tries core *k mod N* first, so the pieces
  of one layer land on different cores and run in parallel. Regions never overlap.
"""

from __future__ import annotations

import math
from collections.abc import Sequence

from pydantic import BaseModel, ConfigDict

from nmhw.core import CoreDescription
from nmhw.deploy.errors import MappingError


class Fragment(BaseModel):
    """One block of a layer's matrix and the core region that holds it."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    layer: str
    index: tuple[int, int]  # (row block, column block)
    rows: tuple[int, int]  # matrix rows [start, stop)
    cols: tuple[int, int]  # matrix columns [start, stop)
    core: int
    row: int  # top-left corner on the core
    col: int

    @property
    def n_rows(self) -> int:
        return self.rows[1] - self.rows[0]

    @property
    def n_cols(self) -> int:
        return self.cols[1] - self.cols[0]

    @property
    def cells(self) -> int:
        return self.n_rows * self.n_cols

    @property
    def core_rows(self) -> tuple[int, int]:
        return (self.row, self.row + self.n_rows)

    @property
    def core_cols(self) -> tuple[int, int]:
        return (self.col, self.col + self.n_cols)


class LayerPlan(BaseModel):
    """A layer's crossbar matrix and its fragments."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    name: str
    rows: int
    cols: int
    fragments: tuple[Fragment, ...]

    @property
    def cells(self) -> int:
        return self.rows * self.cols

    @property
    def cores(self) -> tuple[int, ...]:
        return tuple(sorted({f.core for f in self.fragments}))


class Mapping(BaseModel):
    """Where every weight of a model lives on the chip."""

    model_config = ConfigDict(frozen=True, extra="forbid")

    cores: tuple[CoreDescription, ...]
    layers: tuple[LayerPlan, ...]

    def layer(self, name: str) -> LayerPlan:
        for plan in self.layers:
            if plan.name == name:
                return plan
        known = ", ".join(p.name for p in self.layers)
        raise KeyError(f"no deployed layer named {name!r}; deployed layers: {known}")

    @property
    def fragments(self) -> list[Fragment]:
        return [f for plan in self.layers for f in plan.fragments]

    def cells_used(self, core: int) -> int:
        return sum(f.cells for f in self.fragments if f.core == core)

    def utilisation(self, core: int) -> float:
        return self.cells_used(core) / self.cores[core].cells

    @property
    def cores_used(self) -> int:
        return len({f.core for f in self.fragments})

    @property
    def cells_total(self) -> int:
        return sum(f.cells for f in self.fragments)

    @property
    def devices_total(self) -> int:
        return sum(f.cells * self.cores[f.core].devices_per_cell for f in self.fragments)


def split_sizes(n: int, limit: int) -> list[int]:
    """``n`` cut into the fewest parts of at most ``limit``, sizes differing by at most one."""
    parts = math.ceil(n / limit)
    base, extra = divmod(n, parts)
    return [base + 1] * extra + [base] * (parts - extra)


def _blocks(n: int, limit: int) -> list[tuple[int, int]]:
    bounds, start = [], 0
    for size in split_sizes(n, limit):
        bounds.append((start, start + size))
        start += size
    return bounds


class _Stripe:
    __slots__ = ("col", "used", "width")

    def __init__(self, col: int, width: int) -> None:
        self.col, self.width, self.used = col, width, 0


def _place(
    shapes: Sequence[tuple[str, int, int]], cores: Sequence[CoreDescription]
) -> tuple[LayerPlan, ...] | None:
    """The placement, or None if the greedy packing does not fit."""
    max_rows = min(c.rows for c in cores)
    max_cols = min(c.cols for c in cores)
    pieces = []  # (layer position, flat index k, row block, col block)
    for pos, (_, rows, cols) in enumerate(shapes):
        grid = [(r, c) for r in _blocks(rows, max_rows) for c in _blocks(cols, max_cols)]
        n_col_blocks = math.ceil(cols / max_cols)
        pieces += [(pos, k, divmod(k, n_col_blocks), rc) for k, rc in enumerate(grid)]
    pieces.sort(key=lambda p: (-(p[3][0][1] - p[3][0][0]), p[0], p[1]))
    stripes: list[list[_Stripe]] = [[] for _ in cores]
    placed: list[list[Fragment]] = [[] for _ in shapes]
    n = len(cores)
    for pos, k, index, (rows, cols) in pieces:
        height, width = rows[1] - rows[0], cols[1] - cols[0]
        spot = None
        for core in [(k + i) % n for i in range(n)]:
            spot = _fit(stripes[core], cores[core], height, width)
            if spot is not None:
                break
        if spot is None:
            return None
        stripe, row = spot
        placed[pos].append(
            Fragment(
                layer=shapes[pos][0],
                index=index,
                rows=rows,
                cols=cols,
                core=core,
                row=row,
                col=stripe.col,
            )
        )
    return tuple(
        LayerPlan(
            name=name,
            rows=rows,
            cols=cols,
            fragments=tuple(sorted(placed[pos], key=lambda f: f.index)),
        )
        for pos, (name, rows, cols) in enumerate(shapes)
    )


def _fit(
    stripes: list[_Stripe], core: CoreDescription, height: int, width: int
) -> tuple[_Stripe, int] | None:
    """Best-fitting existing stripe (least rows left over), else a new stripe to the right."""
    fitting = [s for s in stripes if s.width >= width and core.rows - s.used >= height]
    if fitting:
        stripe = min(fitting, key=lambda s: (core.rows - s.used - height, s.width - width))
    else:
        right = stripes[-1].col + stripes[-1].width if stripes else 0
        if core.cols - right < width or core.rows < height:
            return None
        stripe = _Stripe(right, width)
        stripes.append(stripe)
    row = stripe.used
    stripe.used += height
    return stripe, row


def plan_mapping(
    shapes: Sequence[tuple[str, int, int]], cores: Sequence[CoreDescription]
) -> Mapping:
    """Fragments and places matrices ``(name, rows, cols)`` onto ``cores``.

    Raises :class:`MappingError` naming the number of such cores the model would need.
    """
    if not cores:
        raise MappingError("no cores to map onto; deploy with at least one core")
    for name, rows, cols in shapes:
        if rows < 1 or cols < 1:
            raise MappingError(f"layer {name} has an empty {rows} × {cols} matrix")
    layers = _place(shapes, cores)
    if layers is None:
        need = cores_needed(shapes, cores[0])
        cells = sum(r * c for _, r, c in shapes)
        raise MappingError(
            f"the model's {len(shapes)} MVM layers ({cells:,} cells) do not fit onto {len(cores)} "
            f"{cores[0].rows}×{cores[0].cols} core(s); it needs {need} cores: "
            f"deploy with cores={need}",
            ("cores", need),
        )
    return Mapping(cores=tuple(cores), layers=layers)


def cores_needed(shapes: Sequence[tuple[str, int, int]], core: CoreDescription) -> int:
    """The fewest cores like ``core`` onto which this placement fits ``shapes``: found by
    doubling the step from the cells' lower bound, then bisecting (one core at a time took
    20 s for a model needing thousands). The count returned always fits; it is the fewest if
    more cores never make the greedy placement fail, which held in every case tried."""

    def fits(n: int) -> bool:
        return _place(shapes, [core] * n) is not None

    low = max(1, math.ceil(sum(r * c for _, r, c in shapes) / core.cells)) - 1  # never fits
    step = 1
    while not fits(low + step):
        low, step = low + step, step * 2
    high = low + step  # fits; everything up to low did not
    while high - low > 1:
        middle = (low + high) // 2
        low, high = (low, middle) if fits(middle) else (middle, high)
    return high
