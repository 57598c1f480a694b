"""The workers' queue, one line per core: a core's backlog delays that core alone.

A request that changes a core waits for the core's lock. With one queue shared by all workers, a
peer pipelining writes to one core put every worker to sleep on that lock, and a request for an
idle core waited behind them (seconds, then a timeout). Here a worker takes the oldest request
whose core no other worker is running; requests to one core still run in the order they came.
"""

from __future__ import annotations

import itertools
import threading
from collections import deque
from typing import Any, NamedTuple


class Deferred(NamedTuple):
    """What the socket's thread answers for a request it leaves to a worker: its core (None
    or out of range: the worker answers with the error)."""

    core: int | None


class CoreQueues:
    """Jobs per core index; :meth:`take` hands out at most one core's job at a time per core."""

    def __init__(self) -> None:
        self._changed = threading.Condition()
        self._waiting: dict[int | None, deque[tuple[int, Any]]] = {}
        self._running: set[int | None] = set()
        self._arrival = itertools.count()
        self._closed = False

    def put(self, core: int | None, job: Any) -> None:
        with self._changed:
            self._waiting.setdefault(core, deque()).append((next(self._arrival), job))
            self._changed.notify_all()

    def take(self) -> tuple[int | None, Any] | None:
        """The oldest job of a core no worker is running (blocking until there is one), or
        None once :meth:`close` was called. The caller calls :meth:`done` with its core."""
        with self._changed:
            while not self._closed:
                free = [
                    (jobs[0][0], core)
                    for core, jobs in self._waiting.items()
                    if core not in self._running
                ]
                if free:
                    core = min(free)[1]
                    jobs = self._waiting[core]
                    job = jobs.popleft()[1]
                    if not jobs:
                        del self._waiting[core]
                    self._running.add(core)
                    return core, job
                self._changed.wait()
            return None

    def done(self, core: int | None) -> None:
        with self._changed:
            self._running.discard(core)
            self._changed.notify_all()

    def close(self) -> None:
        """Every worker's next :meth:`take` returns None; jobs still queued are dropped."""
        with self._changed:
            self._closed = True
            self._changed.notify_all()
