"""Source.samples: the one reading loop (record, the Rerun logger, info's rate measurement use it)."""

from __future__ import annotations

import numpy as np

from teleview.rig import Rig
from teleview.sensors import Frame, Source


class _Live(Source):
    """Frames 40 ms apart, with a timed-out read (None) between each two, as a live source gives; ``n`` in all."""

    def __init__(self, n: int):
        self.rig = Rig(name="t")
        self._left, self._k, self._gap = n, 0, False
        self.reads = 0

    def read(self, timeout_s=None):
        self.reads += 1
        if self._left == 0:
            self.finished = True
            return None
        self._gap = not self._gap
        if self._gap:
            return None  # nothing arrived within the timeout
        self._left -= 1
        self._k += 1
        return Frame(np.zeros((2, 2, 3), np.uint8), "cam", 1_000 + 40_000_000 * (self._k - 1), self._k)


def test_samples_end_with_the_source_and_skip_timed_out_reads():
    assert [s.seq for s in _Live(5).samples()] == [1, 2, 3, 4, 5]


def test_samples_stop_at_a_count_a_capture_time_span_or_when_told():
    assert [s.seq for s in _Live(50).samples(max_samples=3)] == [1, 2, 3]
    # 0.1 s of capture time: the frames at 0, 40 and 80 ms; the one at 120 ms is not given
    assert [s.seq for s in _Live(50).samples(duration_s=0.1)] == [1, 2, 3]
    src = _Live(50)
    got = []
    for s in src.samples(should_stop=lambda: len(got) >= 4):
        got.append(s.seq)
    assert got == [1, 2, 3, 4]
    assert [s.seq for s in _Live(50).samples(max_samples=0)] == []
