"""The cores one server hosts: one lock per core, the protocol's operations, persistence.

Each operation runs under its core's lock, so concurrent clients never interleave inside one.
After every operation that changes a core (``MUTATING_OPS``) its full ``state_dict()`` is written
atomically to ``state_dir/core-<i>.pt`` while the lock is still held, so the file's weights, clock
and config always match the last acknowledged mutating operation: a server killed at any moment
restarts with exactly the weights its clients were told were programmed. Read-only operations are
not saved, so the RNG state and the counters in the file may lag behind them. If a save fails, the
core is put back to the state it last saved (so memory never holds a change a restart would
lose) and the client gets a ``StateError``. This module knows nothing about sockets.
"""

from __future__ import annotations

import threading
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

import torch

from nmhw.core import MVMCore, check_region
from nmhw.errors import ConfigError, CoreInputError, StateError
from nmhw.io import check_writable, load_state, remove_orphans, save_state
from nmhw.logs import get_logger
from nmhw.remote.errors import ProtocolError
from nmhw.remote.protocol import (
    HEADER_ALLOWANCE_BYTES,
    MUTATING_OPS,
    OP_ARGS,
    AdvanceTimeArgs,
    ColumnsArgs,
    LoadStateArgs,
    NoArgs,
    ProgramArgs,
    RegionArgs,
    decode_tree,
    validate,
    vectors_that_fit,
)

log = get_logger(__name__)

BUSY = object()
"""What ``execute(..., wait=False)`` returns when the core's lock is held: nothing was run."""


ARRAYLESS_OPS = frozenset({"read", "drift_correct", "advance_time", "status", "state"})
"""Operations whose request carries no arrays."""


class HostedCores:
    """Cores served to clients; ``execute`` is the whole server-side behaviour of the protocol.

    ``max_reply_bytes`` (the server's message limit, :meth:`limit_replies`) bounds a matvec's
    reply before it is computed: a small request must not make the server build a huge one."""

    max_reply_bytes: int | None = None

    def __init__(self, cores: Sequence[MVMCore], state_dir: str | Path | None = None) -> None:
        if not cores:
            raise ValueError("a server hosts at least one core")
        self.cores = list(cores)
        self.locks = [threading.Lock() for _ in self.cores]
        self.state_dir = None if state_dir is None else Path(state_dir)
        if self.state_dir is not None:  # refused now, not at the first write a client asks for
            check_writable(self.state_path(0), "the state file of core 0")
        # per core, what a failed save puts back: the state last saved, or the one it started with
        self._saved = [None if self.state_dir is None else c.state_dict() for c in self.cores]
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
            "state": self._state,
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
            if path.exists() or path.is_symlink():  # a dangling link is not "no state"
                try:
                    state = load_state(path)
                except StateError as exc:
                    raise StateError(
                        f"cannot restore core {i}: {exc}; move it aside (the core then starts "
                        "fresh) or put back a copy"
                    ) from None
                try:
                    core.load_state_dict(state)
                except StateError as exc:
                    raise StateError(
                        f"cannot restore core {i} from {path}: {exc}. Serve the backend and config "
                        "it was saved with, or use another state_dir"
                    ) from None
                self._saved[i] = state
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
            self.cores[index] = type(core)(core.config, seed=seed)
            self._persist(index, undo=lambda: self.cores.__setitem__(index, core))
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
        if tensors and op in ARRAYLESS_OPS:  # refused, not silently dropped
            raise CoreInputError(f"{op} takes no arrays")
        lock = self.locks[index]
        if not lock.acquire(blocking=wait):
            return BUSY
        try:
            core = self.cores[index]  # under the lock: a new session may have replaced it
            result = self._ops[op](core, parsed, tensors)
            if op in MUTATING_OPS:
                self._persist(index, undo=lambda: core.load_state_dict(self._saved[index]))
        finally:
            lock.release()
        return result

    def limit_replies(self, max_message_bytes: int) -> None:
        """Bound matvec replies by the server's message limit, which must carry at least one
        vector of the widest core each way."""
        least = HEADER_ALLOWANCE_BYTES + 4 * max(max(c.shape) for c in self.cores)
        if max_message_bytes < least:
            raise ConfigError(
                f"need max_message_bytes >= {least} (one vector and its reply), "
                f"got {max_message_bytes}"
            )
        self.max_reply_bytes = max_message_bytes

    def _persist(self, index: int, undo: Callable[[], None]) -> None:
        """Save core ``index``'s state (under its lock); if that fails, ``undo`` the change."""
        if self.state_dir is None:
            return
        state = self.cores[index].state_dict()
        try:
            save_state(state, self.state_path(index))
        except OSError as exc:
            undo()
            raise StateError(
                f"cannot save core {index}'s state in {self.state_dir} ({exc}); the change was "
                "undone: make that directory writable, or restart `nmhw serve` with another "
                "--state-dir"
            ) from None
        self._saved[index] = state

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
        return core.read(rows=self._span(a.rows), cols=self._span(a.cols))

    def _state(self, core: MVMCore, a: NoArgs, tensors: list[torch.Tensor]) -> dict[str, Any]:
        state, limit = core.state_dict(), self.max_reply_bytes
        size = HEADER_ALLOWANCE_BYTES + _tensor_bytes(state)
        if limit is not None and size > limit:  # the client would refuse the reply itself
            raise ProtocolError(
                f"this core's state is {size:,} bytes, over the server's message limit of "
                f"{limit:,}; restart `nmhw serve` with --max-message-mib {-(-size // 2**20)} "
                "or more"
            )
        return state

    def _matvec(self, core: MVMCore, a: RegionArgs, tensors: list[torch.Tensor]) -> torch.Tensor:
        x = self._one_matrix(tensors, "matvec inputs")
        cols = check_region(self._span(a.cols), core.shape[1], "cols")
        n, limit = x.shape[0], self.max_reply_bytes
        if limit is not None and n > (fit := vectors_that_fit(limit, cols.stop - cols.start)):
            raise ProtocolError(
                f"the reply to a matvec of {n} vectors onto {cols.stop - cols.start} columns "
                f"would exceed the server's message limit of {limit} bytes; send at most {fit} "
                "vectors per request (the remote backend splits its batches itself), or raise "
                "`nmhw serve --max-message-mib`"
            )
        return core.matvec(x, rows=self._span(a.rows), cols=cols)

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


def _tensor_bytes(tree: Any) -> int:
    """The bytes of the tensors in a state tree (dicts and lists of them), as sent whole."""
    if isinstance(tree, torch.Tensor):
        return tree.numel() * tree.element_size()
    if isinstance(tree, dict):
        return sum(_tensor_bytes(v) for v in tree.values())
    if isinstance(tree, (list, tuple)):
        return sum(_tensor_bytes(v) for v in tree)
    return 0
