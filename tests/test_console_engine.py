"""The console engine's loop: what reaches the view producer, and when."""

from __future__ import annotations

import numpy as np

from teleview.console.engine import ConsoleEngine
from teleview.sensors import Frame, Scan, Source
from teleview.sim import SimConfig


class _Listed(Source):
    """A finite source of given samples, in order."""

    def __init__(self, rig, samples):
        self.rig, self._samples = rig, list(samples)

    @property
    def finished(self):
        return not self._samples

    def streams(self):
        return []

    def read(self, timeout_s=None):
        return self._samples.pop(0) if self._samples else None

    def close(self):
        pass


class _Recorder:
    """A producer that records the scan argument of every call."""

    def __init__(self, rig):
        cam = next(iter(rig.cameras.values())).model
        self.streams = {"view": (cam.width, cam.height)}
        self.augmentations, self.novel_views = {}, {}
        self.calls: list[Scan | None] = []

    def process(self, frames, scan):
        self.calls.append(scan)
        f = next(iter(frames.values()))
        return {"view": f.image}, {"total_ms": 0.0}


def test_each_scan_reaches_the_producer_once(tmp_path):
    """A scan is per-scan work (filter, projection, completion): handed over once, then None ('the last one')."""
    from teleview.sim import SimSource

    rig = SimSource(SimConfig(seed=0).with_camera_size(64, 36).with_lidar(columns=64), realtime=False).rig
    cam = next(iter(rig.cameras))
    img = np.zeros((36, 64, 3), np.uint8)
    scans = [Scan(np.zeros((4, 3), np.float32), next(iter(rig.lidars)), 10 * k, k) for k in range(3)]
    samples = []
    for k in range(12):  # four frames of the primary camera per scan
        if k % 4 == 0:
            samples.append(scans[k // 4])
        samples.append(Frame(img, cam, 10 * k + 1, k))
    rec = _Recorder(rig)
    eng = ConsoleEngine(_Listed(rig, samples), rec, on_chunk=lambda *_: None, encode=False, lossless=True)
    eng.start()
    for t in eng._threads:
        t.join(timeout=20)
    got = [s for s in rec.calls if s is not None]
    assert len(rec.calls) == 12  # lossless: one view per primary frame
    assert (
        got == scans
    )  # every scan exactly once, in order (the old loop handed the newest one to every call)
    assert rec.calls.count(None) == 12 - 3
