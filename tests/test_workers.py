"""LatestWorker: the newest item only, one at a time, off the caller's thread, errors counted, priority lowered."""

from __future__ import annotations

import os
import threading
import time

import pytest

from teleview.workers import LatestWorker


def test_a_newer_item_replaces_one_still_waiting_and_each_runs_once():
    gate = threading.Event()
    done: list[int] = []

    def work(item):
        gate.wait(5)
        done.append(item)

    w = LatestWorker(work, "test-latest")
    w.submit(1)
    time.sleep(0.1)  # 1 is in hand, held at the gate
    for k in (2, 3, 4):
        w.submit(k)  # 2 and 3 are replaced while waiting
    gate.set()
    assert w.wait_idle(5)
    w.close()
    assert done == [1, 4] and w.skipped == 2 and w.errors == 0


def test_an_item_that_raises_is_counted_and_the_worker_goes_on():
    done: list[int] = []

    def work(item):
        if item == 0:
            raise ValueError("bad item")
        done.append(item)

    w = LatestWorker(work, "test-latest")
    w.submit(0)
    assert w.wait_idle(5)
    w.submit(7)
    assert w.wait_idle(5)
    w.close()
    assert done == [7] and w.errors == 1


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="thread priorities are a Linux/Unix feature")
def test_the_workers_thread_runs_lower_by_nice():
    seen: list[int] = []
    w = LatestWorker(
        lambda _: seen.append(os.getpriority(os.PRIO_PROCESS, threading.get_native_id())), "t", nice=5
    )
    w.submit(None)  # None is an item too
    assert w.wait_idle(5)
    w.close()
    assert seen == [min(19, os.getpriority(os.PRIO_PROCESS, 0) + 5)]
