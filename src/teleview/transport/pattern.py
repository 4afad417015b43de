"""A live test-pattern camera (a teleview Source): frames stamped with the realtime clock when produced.

For tests, benchmarks and a first run without cameras; the image is a moving gradient with the frame number drawn
as a bar code in the top rows, so a receiver can check which frame it got.
"""

from __future__ import annotations

import time

import numpy as np

from teleview.geometry import CameraModel
from teleview.rig import CameraSpec, Rig
from teleview.sensors import Frame, Source

__all__ = ["PatternSource", "read_barcode", "BARCODE_BITS"]

BARCODE_BITS = 24
_BAR_ROWS = 16


def _pattern_rig(cameras: list[str], width: int, height: int, fps: float) -> Rig:
    f = 0.8 * width
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    specs = {n: CameraSpec(model=CameraModel(n, width, height, K), rate_hz=fps) for n in cameras}
    return Rig(name="pattern", cameras=specs)


class PatternSource(Source):
    """``cameras`` each at ``fps``, ``width`` x ``height``; capture_ns = time.time_ns() when the images are drawn;
    live (paced).

    ``duration_s`` bounds it (None: until closed).
    """

    def __init__(self, cameras=("cam0",), width=640, height=480, fps=25.0, duration_s: float | None = None):
        self.cameras = list(cameras)
        self.width, self.height, self.fps = int(width), int(height), float(fps)
        self.duration_s = duration_s
        self.rig = _pattern_rig(self.cameras, self.width, self.height, self.fps)
        x = np.linspace(0, 255, self.width, dtype=np.float32)
        y = np.linspace(0, 255, self.height, dtype=np.float32)
        self._base = np.stack(
            [
                np.broadcast_to(x, (self.height, self.width)),
                np.broadcast_to(y[:, None], (self.height, self.width)),
                np.full((self.height, self.width), 128.0, np.float32),
            ],
            axis=-1,
        ).astype(np.uint8)
        self._period_ns = int(round(1e9 / self.fps))
        self._t0 = None
        self._tick = 0
        self._pending: list[Frame] = []

    def read(self, timeout_s: float | None = None):
        if self._pending:
            return self._pending.pop(0)
        if self.finished:
            return None
        if self._t0 is None:
            self._t0 = time.monotonic_ns()
        due = self._t0 + self._tick * self._period_ns
        if self.duration_s is not None and self._tick * self._period_ns >= self.duration_s * 1e9:
            self.finished = True
            return None
        wait_s = (due - time.monotonic_ns()) / 1e9
        if timeout_s is not None and wait_s > timeout_s:
            time.sleep(max(timeout_s, 0))
            return None
        if wait_s > 0:
            time.sleep(wait_s)
        elif -wait_s * 1e9 > self._period_ns:  # fell behind (busy machine): a camera does not burst, re-phase
            self._t0 = time.monotonic_ns() - self._tick * self._period_ns
        seq = self._tick
        self._tick += 1
        shift = (seq * 8) % self.width
        images = []
        for _ in self.cameras:
            img = np.roll(self._base, shift, axis=1)
            _draw_barcode(img, seq)
            images.append(img)
        # stamped when the images exist, as a camera driver stamps a frame when it is ready (the synthetic
        # drawing is not transport latency); all cameras of one tick share the time (a synchronised rig)
        now = time.time_ns()
        self._pending.extend(Frame(img, cam, now, seq) for img, cam in zip(images, self.cameras, strict=True))
        return self._pending.pop(0)


def _draw_barcode(img: np.ndarray, value: int) -> None:
    w = img.shape[1] // BARCODE_BITS
    for b in range(BARCODE_BITS):
        img[:_BAR_ROWS, b * w : (b + 1) * w] = 255 if (value >> b) & 1 else 0


def read_barcode(img: np.ndarray) -> int:
    """The frame number drawn by :class:`PatternSource` (survives H.264 coding: each bit is a large block)."""
    w = img.shape[1] // BARCODE_BITS
    rows = img[2 : _BAR_ROWS - 2]
    value = 0
    for b in range(BARCODE_BITS):
        if rows[:, b * w + 2 : (b + 1) * w - 2].mean() > 127:
            value |= 1 << b
    return value


def pattern_size(spec: str) -> tuple[int, int, float]:
    """(width, height, fps) of ``pattern:WxH@FPS`` (``pattern`` alone is 640x480@25); ValueError when malformed or
    out of range (sides even, 16 to MAX_IMAGE_SIDE_PX pixels; fps in (0, 240])."""
    import re

    from teleview.rig.model import MAX_IMAGE_SIDE_PX

    m = re.fullmatch(r"pattern(?::(\d+)x(\d+)(?:@([0-9.]+))?)?", spec.strip())
    if m is None:
        raise ValueError(f"source {spec!r}: expected 'pattern:WIDTHxHEIGHT@FPS', e.g. 'pattern:1280x720@25'")
    w, h = int(m.group(1) or 640), int(m.group(2) or 480)
    fps = float(m.group(3) or 25)
    if (
        not (16 <= w <= MAX_IMAGE_SIDE_PX and 16 <= h <= MAX_IMAGE_SIDE_PX)
        or w % 2
        or h % 2
        or not (0 < fps <= 240)
    ):
        raise ValueError(
            f"source {spec!r}: sides must be even, 16 to {MAX_IMAGE_SIDE_PX} pixels, and fps in (0, 240]"
        )
    return w, h, fps


def parse_pattern_spec(spec: str, cameras, duration_s: float | None = None) -> PatternSource:
    """``pattern:WxH@FPS`` (e.g. ``pattern:1280x720@25``; ``pattern`` alone is 640x480@25) as a PatternSource."""
    w, h, fps = pattern_size(spec)
    return PatternSource(list(cameras), w, h, fps, duration_s=duration_s)
