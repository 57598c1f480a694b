"""The cores one server hosts: one lock per core, the protocol's operations, persistence.

Each operation runs under its core's lock, so concurrent clients never interleave inside one.
After every operation that changes a core (``MUTATING_OPS``) its full ``state_dict()`` is written
atomically to ``state_dir/core-<i>.pt`` while the lock is still held, so the file's weights, clock
and config always match the last acknowledged mutating operation: a server killed at any moment
restarts with exactly the weights its clients were told were programmed. Read-only operations are
not saved, so the RNG state and the counters in the file may lag behind them. This module knows
nothing about sockets.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from nmhw.core import MVMCore
from nmhw.errors import CoreInputError, StateError
from nmhw.io import load_state, remove_orphans, save_state
from nmhw.logs import get_logger
from nmhw.remote.errors import ProtocolError
from nmhw.remote.protocol import (
    MUTATING_OPS,
    OP_ARGS,
    AdvanceTimeArgs,
    ColumnsArgs,
    LoadStateArgs,
    ProgramArgs,
    RegionArgs,
    decode_tree,
    validate,
)

log = get_logger(__name__)

BUSY = object()
"""What ``execute(..., wait=False)`` returns when the core's lock is held: nothing was run."""


class HostedCores:
    """Cores served to clients; ``execute`` is the whole server-side behaviour of the protocol."""

    def __init__(self, cores: Sequence[MVMCore], state_dir: str | Path | None = None) -> None:
        if not cores:
            raise ValueError("a server hosts at least one core")
        self.cores = list(cores)
        self.locks = [threading.Lock() for _ in self.cores]
        self.state_dir = None if state_dir is None else Path(state_dir)
        self._ops: dict[str, Callable[[MVMCore, Any, list[torch.Tensor]], Any]] = {
            "program": self._program,
            "read": self._read,
            "matvec": self._matvec,
            "drift_correct": lambda core, a, t: core.drift_correct(),
            "advance_time": self._advance_time,
            "status": lambda core, a, t: {
                "time_s": core.time_s,
                "stats": core.stats,
                "output_gain": core.output_gain,
            },
            "state": lambda core, a, t: core.state_dict(),
            "load_state": self._load_state,
            "set_output_gain": self._set_output_gain,
        }

    def state_path(self, index: int) -> Path:
        assert self.state_dir is not None
        return self.state_dir / f"core-{index}.pt"

    def restore(self) -> list[int]:
        """Load every saved core state found in ``state_dir``; returns the indices restored."""
        if self.state_dir is None:
            return []
        restored = []
        for i, core in enumerate(self.cores):
            path = self.state_path(i)
            if orphans := remove_orphans(path):  # a server killed while writing left them
                log.info("orphan_temp_files_removed", files=[str(o) for o in orphans])
            if path.exists():
                try:
                    core.load_state_dict(load_state(path))
                except StateError as exc:
                    raise StateError(
                        f"cannot restore core {i} from {path}: {exc}. Serve the backend and config "
                        "it was saved with, or use another state_dir"
                    ) from None
                restored.append(i)
        extra = sorted(
            (index, path)
            for path in self.state_dir.glob("core-*.pt")
            if (index := _core_index(path)) is not None and index >= len(self.cores)
        )
        if extra:
            log.warning("state_files_not_served", files=[str(path) for _, path in extra])
        return restored

    def start_session(self, index: int | None, seed: int) -> None:
        """Replace core ``index`` by a fresh core of its class and config seeded with ``seed``,
        so a client's run is repeatable however long the server has been up (and persist it)."""
        self._check_index("hello with a seed", index)
        with self.locks[index]:
            core = self.cores[index]
            self.cores[index] = fresh = type(core)(core.config, seed=seed)
            if self.state_dir is not None:
                save_state(fresh.state_dict(), self.state_path(index))
        log.info("session_started", core=index, seed=seed)

    def describe(self) -> list[dict[str, Any]]:
        """Each hosted core's description, as JSON values."""
        return [c.describe().model_dump(mode="json") for c in self.cores]

    def execute(
        self,
        op: str,
        index: int | None,
        args: dict[str, Any],
        tensors: list[torch.Tensor],
        *,
        wait: bool = True,
    ) -> Any:
        """Run core operation ``op`` on core ``index``; raises nmhw errors for bad input.

        ``wait=False`` returns :data:`BUSY` at once, without running anything, if another thread
        holds the core's lock."""
        self._check_index(repr(op), index)
        parsed = validate(OP_ARGS[op], args, f"{op} arguments")
        core, lock = self.cores[index], self.locks[index]
        if not lock.acquire(blocking=wait):
            return BUSY
        try:
            result = self._ops[op](core, parsed, tensors)
            if op in MUTATING_OPS and self.state_dir is not None:
                save_state(core.state_dict(), self.state_path(index))
        finally:
            lock.release()
        return result

    def _check_index(self, what: str, index: int | None) -> None:
        if index is None:
            raise ProtocolError(f"{what} needs the index of a core in the header's 'core' field")
        if index >= len(self.cores):
            raise CoreInputError(
                f"core {index} does not exist; this server hosts {len(self.cores)} "
                f"core(s), indices 0..{len(self.cores) - 1}"
            )

    # ------------------------------------------------------------------ operations
    @staticmethod
    def _one_matrix(tensors: list[torch.Tensor], what: str) -> torch.Tensor:
        if len(tensors) != 1 or tensors[0].dtype != torch.float32 or tensors[0].dim() != 2:
            raise CoreInputError(f"{what} must be sent as one 2-D float32 array")
        return tensors[0]

    @staticmethod
    def _span(span: list[int] | None) -> tuple[int, int] | None:
        return None if span is None else (span[0], span[1])

    def _program(
        self, core: MVMCore, a: ProgramArgs, tensors: list[torch.Tensor]
    ) -> dict[str, Any]:
        w = self._one_matrix(tensors, "program weights")
        report = core.program(w, row=a.row, col=a.col, only_changed=a.only_changed)
        return report.model_dump(mode="json")

    def _read(self, core: MVMCore, a: RegionArgs, tensors: list[torch.Tensor]) -> torch.Tensor:
        if tensors:
            raise CoreInputError("read takes no arrays")
        return core.read(rows=self._span(a.rows), cols=self._span(a.cols))

    def _matvec(self, core: MVMCore, a: RegionArgs, tensors: list[torch.Tensor]) -> torch.Tensor:
        x = self._one_matrix(tensors, "matvec inputs")
        return core.matvec(x, rows=self._span(a.rows), cols=self._span(a.cols))

    def _set_output_gain(self, core: MVMCore, a: ColumnsArgs, tensors: list[torch.Tensor]) -> None:
        if len(tensors) != 1 or tensors[0].dtype != torch.float32 or tensors[0].dim() != 1:
            raise CoreInputError("output gains must be sent as one 1-D float32 array")
        core.set_output_gain(tensors[0], cols=self._span(a.cols))

    @staticmethod
    def _advance_time(
        core: MVMCore, a: AdvanceTimeArgs, tensors: list[torch.Tensor]
    ) -> dict[str, float]:
        core.advance_time(a.seconds)
        return {"time_s": core.time_s}

    @staticmethod
    def _load_state(core: MVMCore, a: LoadStateArgs, tensors: list[torch.Tensor]) -> None:
        """Load a client's state, all or nothing: a state that fails halfway is rolled back."""
        state = decode_tree(a.state, tensors)
        before = core.state_dict()
        try:
            core.load_state_dict(state)
        except Exception as exc:
            core.load_state_dict(before)
            if isinstance(exc, StateError):
                raise
            raise StateError(f"the state does not fit this {core.name} core: {exc}") from None


def _core_index(path: Path) -> int | None:
    """The ``i`` of a ``core-<i>.pt`` file name (None for a name of another form)."""
    digits = path.stem.removeprefix("core-")
    return int(digits) if digits.isascii() and digits.isdigit() else None
