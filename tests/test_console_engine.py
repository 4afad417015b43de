"""The console engine's loop: what reaches the view producer, and when."""

from __future__ import annotations

import numpy as np

from teleview.console.engine import ConsoleEngine, shrink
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
    """A page that shows a view at 100 px of its 320 gets it at 100 px (made by ``shrink``, tested against OpenCV's
    area resampling below), the pages are told the new size, and without a width it is full size."""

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
    np.testing.assert_array_equal(eng.last_images["view"], shrink(img, 100, 56))
    assert "no_such_stream" not in eng._display_w
    eng.set_display_width("view", None)
    assert eng._displayed("view", img) is img  # no page says: full size
    eng.set_display_width("view", 5000)
    assert eng._displayed("view", img) is img  # wider than the view: never scaled up


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    return float(10 * np.log10(255.0**2 / np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)))


def test_shrink_matches_opencv_area_resampling_on_a_real_frame(data_dir):
    """The display shrink against the reference, OpenCV's INTER_AREA, on a real KITTI frame scaled to 1280x720:
    identical at exactly half size, within 30 dB PSNR at the ratios a page shows (what plain bilinear misses at
    a quarter size: it skips pixels)."""
    import cv2

    from teleview.sensors.images import read_image_rgb
    frame = data_dir / "kitti" / "object" / "image_2" / "000000.png"
    img = cv2.resize(read_image_rgb(frame), (1280, 720), interpolation=cv2.INTER_CUBIC)
    np.testing.assert_array_equal(shrink(img, 640, 360), cv2.resize(img, (640, 360), interpolation=cv2.INTER_AREA))
    for w, h in ((520, 292), (400, 224), (700, 394), (300, 168)):
        out = shrink(img, w, h)
        assert out.shape == (h, w, 3) and out.dtype == np.uint8
        assert _psnr(out, cv2.resize(img, (w, h), interpolation=cv2.INTER_AREA)) > 30.0, (w, h)
    assert shrink(img, 1280, 720) is img


def test_shrink_averages_detail_finer_than_the_output_instead_of_aliasing():
    """A one-pixel checkerboard shrunk 3.2x is an even grey when averaged (the area oracle); a resampler that
    skips pixels (bilinear alone) shows a pattern of the source's extremes instead."""
    import cv2

    yy, xx = np.mgrid[0:720, 0:1280]
    board = np.repeat((((xx + yy) % 2) * 255).astype(np.uint8)[:, :, None], 3, axis=2)
    out = shrink(board, 400, 225)
    area = cv2.resize(board, (400, 225), interpolation=cv2.INTER_AREA)
    assert abs(float(out.mean()) - float(area.mean())) < 2.0
    assert float(out.std()) < 3.0  # grey everywhere
    assert float(cv2.resize(board, (400, 225), interpolation=cv2.INTER_LINEAR).std()) > 20.0  # the failure it avoids


def test_colourise_depth_is_opencvs_jet_map_of_the_inverse_level():
    """The depth tile's colours against OpenCV's own applyColorMap (JET) of level 255 (1 - d / 30 m), clipped and
    truncated, unknown depth black (the oracle is the map computed with numpy and OpenCV here)."""
    import cv2

    from teleview.views.overlay import colourise_depth

    rng = np.random.default_rng(3)
    depth = (rng.random((90, 160)) * 45).astype(np.float32)
    depth[rng.random((90, 160)) < 0.2] = 0.0
    valid = depth > 0
    level = np.zeros(depth.shape, np.uint8)
    level[valid] = np.clip(255 * (1.0 - depth[valid] / 30.0), 0, 255).astype(np.uint8)
    expected = cv2.applyColorMap(level, cv2.COLORMAP_JET)[:, :, ::-1].copy()
    expected[~valid] = 0
    got = colourise_depth(depth)
    assert got.shape == (90, 160, 3) and got.dtype == np.uint8
    np.testing.assert_array_equal(got, expected)
    np.testing.assert_array_equal(colourise_depth(depth[:, ::2]), expected[:, ::2])  # not contiguous


def test_the_full_streams_are_not_encoded_while_no_page_takes_them():
    """Every page on the low tier (``full_tier`` False, set by the server): a view frame is counted but no full-size
    encoder is made or fed; once a page is back on the full tier it is."""
    from teleview.sim import SimSource

    rig = SimSource(SimConfig(seed=0).with_camera_size(64, 36).with_lidar(columns=64), realtime=False).rig
    eng = ConsoleEngine(_Listed(rig, []), _Recorder(rig), on_chunk=lambda *_: None)
    img = np.zeros((36, 64, 3), np.uint8)
    eng.full_tier = False
    assert eng._publish("view", img, 1, wait=False) is False
    assert "view" not in eng._encoders and eng.stats["view"].frames == 1
    eng.always_full = True  # another consumer (Foxglove) takes the full streams: encoded whatever the pages do
    assert eng._publish("view", img, 2, wait=False) is True
    assert "view" in eng._encoders
    eng.always_full, eng.full_tier = False, True
    assert eng._publish("view", img, 3, wait=False) is True
    eng.stop()
