"""The workers' queue: one core's jobs in order, one at a time; other cores' past them."""

from __future__ import annotations

import threading

from nmhw.remote.dispatch import CoreQueues


def test_a_core_runs_one_job_at_a_time_in_order_and_others_go_past_it():
    queues = CoreQueues()
    for core, job in [(0, "a"), (0, "b"), (1, "c"), (None, "d")]:
        queues.put(core, job)
    assert queues.take() == (0, "a")
    assert queues.take() == (1, "c")  # "b" waits: core 0 is running "a"
    assert queues.take() == (None, "d")  # a request without a core queues too
    queues.done(0)
    assert queues.take() == (0, "b")


def test_close_wakes_a_waiting_worker():
    queues, taken = CoreQueues(), []
    worker = threading.Thread(target=lambda: taken.append(queues.take()))
    worker.start()
    queues.close()
    worker.join(5)
    assert not worker.is_alive() and taken == [None]
