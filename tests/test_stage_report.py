"""StageReport: the one summary of many frames' stage times and flags. Oracles: numpy's median, mean and
percentile of the same numbers, kept by hand; flag kinds counted by hand."""

from __future__ import annotations

import numpy as np

from teleview.views import Flag, StageReport


def test_statistics_are_numpys_of_what_was_added_and_the_window_keeps_the_last():
    rng = np.random.default_rng(3)
    totals = rng.gamma(3.0, 7.0, 57)
    every, last = StageReport(), StageReport(window=20)
    for i, t in enumerate(totals):
        ms = {"total": t, "novel": t / 3} if i % 4 else {"total": t}  # a stage some frames do not report
        flags = [Flag("stale_scan: 300 ms old")] if i % 5 == 0 else ["missing_frame: cam_b"] if i == 7 else []
        every.add(ms, flags)
        last.add(ms, flags)
    assert every.frames == last.frames == 57
    assert every.median_ms()["total"] == np.median(totals)
    assert every.mean_ms()["total"] == np.mean(totals)
    assert every.percentile_ms(90)["total"] == np.percentile(totals, 90)
    novel = np.array([t / 3 for i, t in enumerate(totals) if i % 4])
    assert every.median_ms()["novel"] == np.median(novel)
    np.testing.assert_array_equal(last.times("total"), totals[-20:])
    assert last.median_ms()["total"] == np.median(totals[-20:])
    assert dict(every.flag_kinds) == {"stale_scan": 12, "missing_frame": 1}
    assert StageReport().median_ms() == {} and StageReport().times("total").size == 0

