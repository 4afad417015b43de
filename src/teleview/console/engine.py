"""The console's pipeline: source -> latest frames -> views -> H.264 encoders -> subscribers.

Three threads: one pulls the source (a live source paces itself), one encodes the cameras' newest frames, one
computes the views on the newest frames and scan, so a slow view stage drops frames (counted per stream) instead of
delaying capture. The views follow the inputs: they are computed for each new frame of the primary camera that
arrives while the last ones are done (or at most at ``view_rate_hz`` when that is set). A source that delivers its
cameras already encoded (the transport's display node) has them forwarded as they arrived, never decoded and
encoded again for the page. Capture times are mapped from the rig clock onto the wall clock once, at the first
sample, so latency = presentation wall time - mapped capture time.
"""

from __future__ import annotations

import collections
import logging
import statistics
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field, replace

import cv2
import numpy as np

from teleview.sensors import Frame, LatestFrames, Scan, Source
from teleview.transport.h264_encoder import EncodedChunk, H264Encoder
from teleview.views.report import StageReport

log = logging.getLogger(__name__)

__all__ = ["ConsoleEngine", "StreamStats", "LOW_TIER_SCALE", "low_tier_bitrate_kbit_s"]

#: the low tier (pages on a slow link or a slow browser): every stream at this fraction of its size
LOW_TIER_SCALE = 0.5


def low_tier_bitrate_kbit_s(width: int, height: int, full_kbit_s: int) -> int:
    """The low tier's bitrate for a stream of ``width`` x ``height`` (its low size): 30 % of the full bitrate's
    bits per pixel at 1280x720, at least 120 kbit/s; the demo's six streams then take about 1.3 Mbit/s."""
    return int(max(120, round(full_kbit_s * width * height / (1280 * 720) * 0.3)))


@dataclass
class StreamStats:
    """Per-stream counters shown on the page."""

    name: str
    width: int
    height: int
    kind: str  # 'camera' or 'view'
    frames: int = 0
    dropped: int = 0
    bad: int = 0
    encode_ms: collections.deque = field(default_factory=lambda: collections.deque(maxlen=100))
    times: collections.deque = field(default_factory=lambda: collections.deque(maxlen=50))
    browser_latency_ms: float | None = None

    def rate_hz(self) -> float:
        if len(self.times) < 3 or self.times[-1] <= self.times[0]:
            return 0.0
        return (len(self.times) - 1) / (self.times[-1] - self.times[0])

    def as_dict(self) -> dict:
        return {
            "name": self.name,
            "kind": self.kind,
            "width": self.width,
            "height": self.height,
            "frames": self.frames,
            "dropped": self.dropped,
            "bad": self.bad,
            "rate_hz": round(self.rate_hz(), 2),
            "encode_ms": round(statistics.median(self.encode_ms), 2) if self.encode_ms else None,
            "latency_ms": self.browser_latency_ms,
        }


#: the narrowest a view stream is made for a page (pixels)
MIN_DISPLAY_WIDTH = 64


def _even(n: int) -> int:
    return n - (n % 2)


def shrink(image: np.ndarray, width: int, height: int) -> np.ndarray:
    """``image`` scaled down to ``width`` x ``height`` for display: halved by area averaging while it stays at
    least twice that size, then bilinear for the ratio left (below 2, so nothing aliases). OpenCV's area
    resampling at a fractional ratio takes about six times as long for a similar picture."""
    while image.shape[1] >= 2 * width and image.shape[0] >= 2 * height:
        image = cv2.resize(image, None, fx=0.5, fy=0.5, interpolation=cv2.INTER_AREA)
    if image.shape[1] == width and image.shape[0] == height:
        return image
    return cv2.resize(image, (width, height), interpolation=cv2.INTER_LINEAR)


class ConsoleEngine:
    """Runs a source and a view producer; ``on_chunk(stream_name, chunk)`` receives every encoded access unit."""

    def __init__(
        self,
        source: Source,
        producer,
        on_chunk: Callable[[str, EncodedChunk], None],
        view_rate_hz: float = 0.0,
        encode: bool = True,
        bitrate_kbit_s: int = 4000,
        lossless: bool = False,
        on_image: Callable[[str, np.ndarray, int], None] | None = None,
    ):
        self.source = source
        self.rig = source.rig
        self.producer = producer
        self.on_chunk = on_chunk
        self.view_period_s = 1.0 / view_rate_hz if view_rate_hz > 0 else 0.0
        self.encode = encode
        self.bitrate_kbit_s = bitrate_kbit_s
        #: lossless: the source waits for the processor (recordings, headless runs); live sources drop instead
        self.lossless = lossless
        self.on_image = on_image
        self.stats: dict[str, StreamStats] = {}
        for name, spec in self.rig.cameras.items():
            self.stats[name] = StreamStats(name, _even(spec.model.width), _even(spec.model.height), "camera")
        for name, (w, h) in producer.streams.items():
            self.stats[name] = StreamStats(name, _even(w), _even(h), "view")
        self.scans = 0
        self.bad_samples = 0
        #: the view producer's stage times over its last 100 frames
        self.stage_ms = StageReport(window=100)
        self.offset_ns: int | None = None  # wall_ns - rig capture_ns
        self._encoders: dict[str, H264Encoder] = {}
        self._latest = LatestFrames()
        self._cond = threading.Condition()
        self._stop = threading.Event()
        self._threads: list[threading.Thread] = []
        self._last_view = 0.0
        #: cameras whose H.264 the source hands over as it arrived: forwarded, not encoded again
        self.passthrough: set[str] = set()
        if encode and getattr(source, "passthrough", False) and hasattr(source, "on_encoded"):
            self.passthrough = set(getattr(source, "inputs", {})) & set(self.rig.cameras)
            source.on_encoded = self._on_encoded
        self.primary = next(iter(self.rig.cameras), None)
        self._view_due = False
        self._view_busy = False
        self._views_done = 0
        self.last_images: dict[str, np.ndarray] = {}
        #: called with a stream's name when its size changed (the server tells the pages)
        self.on_stream_change: Callable[[str], None] | None = None
        #: while True (a page is on the low tier) every stream is also encoded small, to ``on_low_chunk``
        self.low_tier = False
        #: while False (every page is on the low tier) the full-size streams are not encoded, unless
        #: ``always_full`` (another consumer of every chunk, such as a Foxglove server, takes them)
        self.full_tier = True
        self._always_full = False
        self.on_low_chunk: Callable[[str, EncodedChunk], None] | None = None
        #: called with every scan the source delivers, on the capture thread outside the lock (must not raise)
        self.on_scan: Callable[[Scan], None] | None = None
        self._low: dict[str, H264Encoder] = {}
        #: view stream -> the widest any page shows it at (device pixels); None: its own width
        self._display_w: dict[str, int | None] = {}
        self.error: BaseException | None = None

    # -- control ----------------------------------------------------------------------------------------------
    def start(self) -> None:
        loops = [(self._capture_loop, "console-capture"), (self._process_loop, "console-cameras")]
        if self.producer.streams:
            loops.append((self._view_loop, "console-views"))
        for target, name in loops:
            t = threading.Thread(target=target, name=name, daemon=True)
            t.start()
            self._threads.append(t)

    def stop(self) -> None:
        self._stop.set()
        with self._cond:
            self._cond.notify_all()
        for t in self._threads:
            t.join(timeout=5)
        self.source.close()
        close = getattr(self.producer, "close", None)
        if close is not None:
            close()
        for enc in [*self._encoders.values(), *self._low.values()]:
            enc.close()

    @property
    def finished(self) -> bool:
        return self._stop.is_set() or (bool(self._threads) and not any(t.is_alive() for t in self._threads))

    def request_key_frame(self, stream: str | None = None, tier: int = 0) -> None:
        """The next access unit of ``stream`` (every stream when None) on ``tier`` (0 full, 1 low) is a key frame."""
        if tier == 1:
            for name, enc in self._low.items():
                if stream is None or name == stream:
                    enc.request_key_frame()
            return
        for name, enc in self._encoders.items():
            if stream is None or name == stream:
                enc.request_key_frame()
        for name in self.passthrough:
            if stream is None or name == stream:
                self.source.request_key_frame(name)

    def wait_idle(self, timeout_s: float = 10.0) -> bool:
        """Wait until every frame taken from the source has been shown and its views computed; False on timeout."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while self._latest.has_fresh or self._view_due or self._view_busy:
                left = deadline - time.monotonic()
                if left <= 0 or not any(t.is_alive() for t in self._threads[1:]):
                    return False
                self._cond.wait(timeout=min(left, 0.5))
        return True

    def _clock_offset(self, first_capture_ns: int) -> int:
        """Wall-clock ns minus the source's capture ns. A source that paces itself says so (``wall_from_rig_ns``);
        capture times already on the Unix epoch (live GStreamer, the transport) need none; anything else is
        mapped so its first sample is captured now."""
        known = getattr(self.source, "wall_from_rig_ns", None)
        if known is not None:
            return int(known)
        now = time.time_ns()
        if abs(now - first_capture_ns) < 24 * 3600 * 10**9:
            return 0
        return now - first_capture_ns

    def capture_wall_ns(self, capture_ns: int) -> int:
        return capture_ns + (self.offset_ns or 0)

    # -- threads ----------------------------------------------------------------------------------------------
    def _capture_loop(self) -> None:
        try:
            while not self._stop.is_set():
                sample = self.source.read(timeout_s=0.5)
                if sample is None:
                    if self.source.finished:
                        break
                    continue
                if self.offset_ns is None:
                    self.offset_ns = self._clock_offset(sample.capture_ns)
                with self._cond:
                    while (
                        self.lossless
                        and (self._latest.has_fresh or self._view_due or self._view_busy)
                        and not self._stop.is_set()
                    ):
                        self._cond.wait(timeout=0.5)
                    if isinstance(sample, Scan):
                        self._latest.add(sample)
                        self.scans += 1
                    elif isinstance(sample, Frame):
                        st = self.stats.get(sample.camera)
                        if st is None:
                            self.bad_samples += 1
                            continue
                        if self._latest.add(sample) is not None and sample.camera not in self.passthrough:
                            st.dropped += 1  # the processor did not get to the previous frame
                    self._cond.notify_all()
                if isinstance(sample, Scan) and self.on_scan is not None:
                    self.on_scan(sample)
            if self.lossless:  # a finite source's last frames still get their views
                self.wait_idle(timeout_s=60.0)
        except Exception as exc:  # a source that dies ends the run; the page shows why
            log.exception("source failed")
            self.error = exc
        finally:
            self._stop.set()
            with self._cond:
                self._cond.notify_all()

    def _process_loop(self) -> None:
        """Encode each camera's newest frame as it arrives."""
        while True:
            with self._cond:
                while not self._latest.has_fresh and not self._stop.is_set():
                    self._cond.wait(timeout=0.5)
                if self._stop.is_set() and not self._latest.has_fresh:
                    return
                frames = self._latest.take_fresh()
                if self.primary in frames or self.primary not in self._latest.frames:
                    self._view_due = bool(self.producer.streams)
                self._cond.notify_all()
            for name, frame in frames.items():
                self._publish(name, frame.image, frame.capture_ns, encode=name not in self.passthrough)

    def _view_loop(self) -> None:
        """Run the view producer on the newest frames and scan, at most at the view rate; a slow producer skips
        frames rather than delaying the camera streams."""
        while True:
            with self._cond:
                while not self._view_due and not self._stop.is_set():
                    self._cond.wait(timeout=0.5)
                if self._stop.is_set():
                    return
                self._view_due = False
                self._view_busy = True
                frames = dict(self._latest.frames)
                # each scan goes to the producer once; None: it keeps using the last (its per-scan work is done)
                scan = self._latest.take_scan()
            wait = self.view_period_s - (time.monotonic() - self._last_view)
            if wait > 0 and not self.lossless:
                time.sleep(wait)
            self._last_view = time.monotonic()
            capture_ns = max(f.capture_ns for f in frames.values())
            try:
                images, stage_ms = self.producer.process(frames, scan)
                self.stage_ms.add(stage_ms)
                # every view's encoder gets its frame first, so they encode side by side
                pushed = [
                    name
                    for name, image in images.items()
                    if self._publish(name, self._displayed(name, image), capture_ns, wait=False)
                ]
                for name in pushed:
                    self._collect(name)
            except Exception:  # a bad frame or scan must not end the live loop
                log.exception("view producer failed on frame at %d ns", capture_ns)
                for name in self.producer.streams:
                    self.stats[name].bad += 1
            finally:
                with self._cond:
                    self._view_busy = False
                    self._views_done += 1
                    self._cond.notify_all()

    def _publish(
        self, name: str, image: np.ndarray, capture_ns: int, encode: bool = True, wait: bool = True
    ) -> bool:
        """Show ``image`` as stream ``name``: count it, hand it to ``on_image``, and encode it (``wait``: and send
        its access units now; otherwise :meth:`_collect` does). True when a frame was handed to the encoder."""
        st = self.stats[name]
        if image.ndim != 3 or image.shape[2] != 3 or min(image.shape[:2]) < 2:
            st.bad += 1
            return False
        if image.shape[:2] != (st.height, st.width) and (
            _even(image.shape[0]),
            _even(image.shape[1]),
        ) != (st.height, st.width):
            self._resize(name, _even(image.shape[1]), _even(image.shape[0]))
        img = image[: st.height, : st.width]
        self.last_images[name] = img
        if self.on_image is not None:
            self.on_image(name, image, capture_ns)
        if self.low_tier and self.encode and self.on_low_chunk is not None:
            self._encode_low(name, img, capture_ns)
        if not encode:
            return False
        st.frames += 1
        st.times.append(time.monotonic())
        if not self.encode or not (self.full_tier or self.always_full):
            return False
        enc = self._encoders.get(name)
        if enc is None:
            enc = self._encoders[name] = self._new_encoder(name, st.width, st.height, self.bitrate_kbit_s)
        t0 = time.perf_counter()
        enc.push(img, self.capture_wall_ns(capture_ns))
        st.encode_ms.append((time.perf_counter() - t0) * 1e3)
        if wait:
            self._collect(name)
        return True

    def _new_encoder(self, name: str, width: int, height: int, bitrate_kbit_s: int) -> H264Encoder:
        """An encoder for stream ``name`` at its nominal rate, a key frame every second."""
        fps = self.rig.cameras[name].rate_hz if name in self.rig.cameras else self._view_fps()
        return H264Encoder(
            width, height, fps=fps, bitrate_kbit_s=bitrate_kbit_s, key_interval=max(1, round(fps))
        )

    def _encode_low(self, name: str, img: np.ndarray, capture_ns: int) -> None:
        """Encode ``img`` on the low tier (LOW_TIER_SCALE of its size, low bitrate) and send it."""
        st = self.stats[name]
        lw = max(2, _even(round(st.width * LOW_TIER_SCALE)))
        lh = max(2, _even(round(st.height * LOW_TIER_SCALE)))
        enc = self._low.get(name)
        if enc is None or (enc.width, enc.height) != (lw, lh):
            if enc is not None:
                enc.close()
            enc = self._low[name] = self._new_encoder(
                name, lw, lh, low_tier_bitrate_kbit_s(lw, lh, self.bitrate_kbit_s)
            )
        small = shrink(img, lw, lh)
        for chunk in enc.encode(small, self.capture_wall_ns(capture_ns)):
            self.on_low_chunk(name, chunk)

    @property
    def always_full(self) -> bool:
        """Another consumer of every chunk (a Foxglove server) takes the full-size streams: they are encoded, and
        the views made, at full size whatever the pages show."""
        return self._always_full

    @always_full.setter
    def always_full(self, on: bool) -> None:
        self._always_full = bool(on)
        self._choose_view_scale()

    def set_display_width(self, stream: str, width: int | None) -> None:
        """The widest any page shows view ``stream`` at (device pixels; None: no page says): the view is encoded no
        wider than that (nor than its own width), so no page decodes pixels it does not show; while the augmented
        view is shown at half camera A's width or less, the views are made from half-size frames."""
        if stream in self.producer.streams:
            self._display_w[stream] = None if width is None else max(MIN_DISPLAY_WIDTH, int(width))
            self._choose_view_scale()

    def _choose_view_scale(self) -> None:
        """Half-size frames for the views while every page shows the augmented view at half camera A's width or
        less (and no consumer takes the full size), else full size."""
        setter = getattr(self.producer, "set_view_scale", None)
        source_rig = getattr(self.producer, "source_rig", None)
        if setter is None or source_rig is None:
            return
        shown = self._display_w.get("augmented")
        full_w = source_rig.camera(self.producer.pipeline.camera_a).width
        half = shown is not None and not self._always_full and shown <= full_w // 2
        setter(0.5 if half else 1.0)

    def _displayed(self, name: str, image: np.ndarray) -> np.ndarray:
        """``image`` scaled down to the width the pages show stream ``name`` at (:func:`shrink`), if narrower."""
        cap = self._display_w.get(name)
        h, w = image.shape[:2]
        if cap is None or w <= cap or image.ndim != 3:
            return image
        nw = _even(cap)
        nh = max(2, _even(round(h * nw / w)))
        return shrink(image, nw, nh)

    def _resize(self, name: str, width: int, height: int) -> None:
        """Stream ``name`` changed size (a source whose frames carry their own rig): its encoder starts again at
        the new size and ``on_stream_change(name)`` tells the pages."""
        st = self.stats[name]
        st.width, st.height = width, height
        enc = self._encoders.pop(name, None)
        if enc is not None:
            enc.close()
        if self.on_stream_change is not None:
            self.on_stream_change(name)

    def _collect(self, name: str) -> None:
        """Send the access units stream ``name``'s encoder has made."""
        t0 = time.perf_counter()
        chunks = self._encoders[name].pull()
        if self.stats[name].encode_ms:
            self.stats[name].encode_ms[-1] += (time.perf_counter() - t0) * 1e3
        for chunk in chunks:
            self.on_chunk(name, chunk)

    def _view_fps(self) -> float:
        """The views' nominal rate (the encoders' rate control): ``view_rate_hz``, else the primary camera's."""
        if self.view_period_s > 0:
            return 1.0 / self.view_period_s
        spec = self.rig.cameras.get(self.primary) if self.primary else None
        return spec.rate_hz if spec is not None and spec.rate_hz > 0 else 25.0

    def _on_encoded(self, name: str, chunk: EncodedChunk) -> None:
        """A camera's access unit as the source received it: forwarded to the page as is."""
        if name not in self.passthrough or self.offset_ns is None:
            return
        st = self.stats[name]
        st.frames += 1
        st.times.append(time.monotonic())
        self.on_chunk(name, replace(chunk, capture_ns=self.capture_wall_ns(chunk.capture_ns)))

    def snapshot(self) -> dict:
        """Everything the page's stats panel shows."""
        return {
            "streams": [s.as_dict() for s in self.stats.values()],
            "stages_ms": {k: round(v, 2) for k, v in self.stage_ms.median_ms().items()},
            "scans": self.scans,
            "bad_samples": self.bad_samples,
            "augmentations": dict(self.producer.augmentations),
            "motion": getattr(self.producer, "motion", None),
            "error": None if self.error is None else str(self.error),
        }
