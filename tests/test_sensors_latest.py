"""LatestFrames: the newest frame per camera and the newest scan. Expected values worked out by hand per test."""

from __future__ import annotations

import numpy as np

from teleview.sensors import Frame, LatestFrames, Scan


def _frame(camera: str, t_ns: int, seq: int = 0) -> Frame:
    return Frame(np.zeros((2, 2, 3), np.uint8), camera, t_ns, seq)


def _scan(t_ns: int, seq: int = 0) -> Scan:
    return Scan(np.zeros((1, 3), np.float32), "lidar", t_ns, seq)


def test_keeps_the_newest_frame_per_camera_and_counts_the_ones_never_taken():
    lf = LatestFrames()
    a0, a1, b0 = _frame("a", 0), _frame("a", 40), _frame("b", 1)
    assert lf.add(a0) is None
    assert lf.add(b0) is None
    assert lf.add(a1) is a0  # a0 was still fresh: replaced unseen
    assert lf.frames == {"a": a1, "b": b0}
    assert lf.replaced == {"a": 1} and lf.delivered == {"a": 2, "b": 1}
    fresh = lf.take_fresh()
    assert list(fresh) == ["a", "b"] and fresh["a"] is a1
    assert not lf.has_fresh and lf.take_fresh() == {}
    # a frame replacing one that was taken was not lost
    assert lf.add(_frame("a", 80)) is None and lf.replaced["a"] == 1
    assert lf.is_fresh("a") and not lf.is_fresh("b")
    assert set(lf.frames) == {"a", "b"}  # taking fresh frames keeps them as the newest


def test_take_removes_an_instant_and_a_scan_is_handed_out_once():
    lf = LatestFrames()
    lf.add(_frame("left", 0))
    lf.add(_frame("right", 2))
    pair = lf.take(("left", "right", "absent"))
    assert set(pair) == {"left", "right"} and lf.frames == {} and not lf.has_fresh
    s0, s1 = _scan(0, 0), _scan(100, 1)
    assert lf.take_scan() is None
    assert lf.add(s0) is None
    assert lf.add(s1) is s0  # s0 never taken
    assert lf.take_scan() is s1 and lf.take_scan() is None
    assert lf.scan is s1  # still the newest, for whoever draws it again
    assert lf.add(_scan(200, 2)) is None  # s1 was taken
    assert lf.delivered["lidar"] == 3
