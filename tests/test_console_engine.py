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


def test_views_are_encoded_no_wider_than_the_pages_show_them():
    """A page that shows a view at 100 px of its 320 gets it at 100 px (area-averaged: the oracle is cv2.resize
    INTER_AREA of the producer's image), the pages are told the new size, and without a width it is full size."""
    import cv2

    from teleview.sim import SimSource

    rig = SimSource(SimConfig(seed=0).with_camera_size(320, 180).with_lidar(columns=64), realtime=False).rig
    cam = next(iter(rig.cameras))
    yy, xx = np.mgrid[0:180, 0:320]
    img = np.stack([xx % 256, yy % 256, (xx * yy) % 256], -1).astype(np.uint8)
    samples = [Frame(img, cam, 10 * k + 1, k) for k in range(9)]
    rec = _Recorder(rig)
    eng = ConsoleEngine(_Listed(rig, samples), rec, on_chunk=lambda *_: None, encode=False, lossless=True)
    changed, sizes = [], []
    eng.on_stream_change = changed.append
    eng.on_image = lambda name, image, ns: sizes.append(image.shape[:2]) if name == "view" else None
    eng.set_display_width("view", 101)  # odd: made even
    eng.set_display_width("no_such_stream", 50)  # not a view: ignored
    eng.start()
    for t in eng._threads:
        t.join(timeout=20)
    assert set(sizes) == {(56, 100)} and changed[0] == "view"
    assert (eng.stats["view"].width, eng.stats["view"].height) == (100, 56)
    np.testing.assert_array_equal(
        eng.last_images["view"], cv2.resize(img, (100, 56), interpolation=cv2.INTER_AREA)
    )
    assert "no_such_stream" not in eng._display_w
    eng.set_display_width("view", None)
    assert eng._displayed("view", img) is img  # no page says: full size
    eng.set_display_width("view", 5000)
    assert eng._displayed("view", img) is img  # wider than the view: never scaled up
