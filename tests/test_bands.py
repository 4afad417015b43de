"""run_in_bands: the bands' result is the serial call's, and each calling thread has its own band workers, which
run at that thread's scheduling priority (the live console's scan thread runs below the frames)."""

from __future__ import annotations

import os
import threading

import numpy as np
import pytest

from teleview.depth.bands import run_in_bands


def _fill(out, lo, hi):
    out[lo:hi] = np.arange(lo, hi) ** 2
    return hi - lo


def test_bands_give_the_serial_result():
    out = np.zeros(1000, np.int64)
    counts = run_in_bands(_fill, 1000, 3, 1000, 10, out)
    np.testing.assert_array_equal(out, np.arange(1000) ** 2)  # the oracle: one serial call
    assert sum(counts) == 1000 and len(counts) == 3
    assert run_in_bands(_fill, 1000, 3, 5, 10, out) == [1000]  # too little work: one call


@pytest.mark.skipif(not hasattr(os, "setpriority"), reason="thread priorities are a Linux/Unix feature")
def test_each_caller_has_its_own_workers_at_its_own_priority():
    seen: dict[str, set] = {"low": set(), "normal": set()}
    nice: dict[str, set] = {"low": set(), "normal": set()}

    def record(tag, lo, hi):
        if lo > 0:  # a worker's band (the first band runs in the caller)
            seen[tag].add(threading.get_ident())
            nice[tag].add(os.getpriority(os.PRIO_PROCESS, threading.get_native_id()))
        return hi - lo

    def caller(tag, increment):
        if increment:
            os.setpriority(os.PRIO_PROCESS, threading.get_native_id(), increment)
        for _ in range(5):
            run_in_bands(record, 100, 2, 100, 1, tag)

    base = os.getpriority(os.PRIO_PROCESS, threading.get_native_id())
    threads = [threading.Thread(target=caller, args=("low", 5)), threading.Thread(target=caller, args=("normal", 0))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert seen["low"] and seen["normal"] and not (seen["low"] & seen["normal"])
    assert nice["low"] == {min(19, base + 5)} and nice["normal"] == {base}
