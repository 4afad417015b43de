"""A synchronous H.264 encoder (GStreamer x264enc behind appsrc/appsink) for WebCodecs clients.

Frames in: (H, W, 3) uint8 RGB with their capture time in ns. Access units out: Annex-B byte-stream H.264
(constrained baseline, SPS/PPS repeated before every key frame), so a browser's ``VideoDecoder`` configured with
``codec: 'avc1.42E01F'`` and no description decodes it, joining at any key frame.
"""

from __future__ import annotations

import threading
from collections import deque
from dataclasses import dataclass

import cv2
import numpy as np

from .gst import TransportError, init

__all__ = ["EncodedChunk", "H264Encoder"]


@dataclass(frozen=True)
class EncodedChunk:
    """One H.264 access unit: Annex-B bytes, key frame flag, the capture time of the frame it encodes (ns)."""

    data: bytes
    key: bool
    capture_ns: int
    width: int
    height: int


class H264Encoder:
    """Encode RGB frames to H.264 one at a time (x264enc tune=zerolatency: one access unit per input frame)."""

    def __init__(
        self,
        width: int,
        height: int,
        fps: float = 25.0,
        bitrate_kbit_s: int = 4000,
        key_interval: int = 25,
        *,
        quantizer: int | None = None,
        speed_preset: str = "ultrafast",
        profile: str = "constrained-baseline",
    ):
        """``quantizer`` (0-50, lower is better): constant quality instead of ``bitrate_kbit_s`` (x264's CRF, for
        recordings); ``speed_preset`` and ``profile`` as x264enc and H.264 name them (no B-frames either way)."""
        Gst = init()
        if quantizer is not None and not 0 <= int(quantizer) <= 50:
            raise TransportError(f"H.264 quantizer must be 0 to 50, got {quantizer}")
        # in constant-quality mode x264enc takes bitrate as the rate cap (VBV): set far above what the quality needs
        rate = (
            f"pass=qual quantizer={int(quantizer)} bitrate=1000000"
            if quantizer is not None
            else f"bitrate={int(bitrate_kbit_s)}"
        )
        self.width, self.height = int(width), int(height)
        if self.width % 2 or self.height % 2:
            raise TransportError(f"H.264 needs even image sizes, got {self.width}x{self.height}")
        num = max(1, round(fps * 1000))
        # OpenCV's RGB -> I420 (BT.601) is several times faster than videoconvert's; GStreamer's I420 layout is the
        # packed one OpenCV writes when the width is a multiple of 8
        self.i420 = self.width % 8 == 0
        raw = (
            f"video/x-raw,format=I420,width={self.width},height={self.height},framerate={num}/1000,"
            "colorimetry=bt601 "
            if self.i420
            else f"video/x-raw,format=RGB,width={self.width},height={self.height},framerate={num}/1000 "
            "! videoconvert ! video/x-raw,format=I420 "
        )
        desc = (
            f"appsrc name=src is-live=true format=time do-timestamp=false block=false caps={raw}"
            f"! x264enc tune=zerolatency speed-preset={speed_preset} {rate} "
            f"key-int-max={int(key_interval)} bframes=0 threads=1 sliced-threads=false "
            f"! video/x-h264,profile={profile} "
            f"! h264parse config-interval=-1 ! video/x-h264,stream-format=byte-stream,alignment=au "
            f"! appsink name=sink sync=false emit-signals=false max-buffers=8 drop=false"
        )
        try:
            self._pipeline = Gst.parse_launch(desc)
        except Exception as exc:  # GLib.Error
            raise TransportError(
                f"cannot build the H.264 encoder pipeline ({exc}); is gstreamer1.0-plugins-ugly installed?"
            ) from exc
        self._gst = Gst
        self._src = self._pipeline.get_by_name("src")
        self._sink = self._pipeline.get_by_name("sink")
        self._lock = threading.Lock()
        # x264enc with tune=zerolatency and no B-frames emits access units in input order, one per frame
        self._pending_capture_ns: deque[int] = deque(maxlen=64)
        self._count = 0
        self._frame_ns = int(1e9 / fps)
        self._force_key = False
        self._pushed = self._pulled = 0
        if self._pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            raise TransportError("the H.264 encoder pipeline failed to start")

    def request_key_frame(self) -> None:
        """Make the next encoded frame a key frame (a new client joined)."""
        self._force_key = True

    def encode(self, image: np.ndarray, capture_ns: int, timeout_s: float = 1.0) -> list[EncodedChunk]:
        """Push one frame and return the access units the encoder has ready (usually exactly this frame's)."""
        self.push(image, capture_ns)
        return self.pull(timeout_s)

    def _rgb_rows(self, img: np.ndarray) -> bytes:
        """RGB rows as GStreamer lays them out: each row padded to a multiple of 4 bytes."""
        row = self.width * 3
        stride = (row + 3) // 4 * 4
        if stride == row:
            return np.ascontiguousarray(img).tobytes()
        padded = np.zeros((self.height, stride), np.uint8)
        padded[:, :row] = img.reshape(self.height, row)
        return padded.tobytes()

    def push(self, image: np.ndarray, capture_ns: int) -> None:
        """Hand one frame to the encoder, which encodes it in its own thread; :meth:`pull` collects the result.
        Pushing several encoders first and then pulling each encodes them side by side. ``image`` is RGB, or (when
        the width is a multiple of 8) packed I420 planes, ((H * 3 / 2), W) uint8, BT.601 limited range."""
        Gst = self._gst
        img = np.asarray(image)
        if self.i420 and img.shape == (self.height * 3 // 2, self.width) and img.dtype == np.uint8:
            # I420 planes made by the caller (BT.601, limited range)
            data = np.ascontiguousarray(img).tobytes()
        elif img.shape != (self.height, self.width, 3) or img.dtype != np.uint8:
            raise TransportError(
                f"encoder expects ({self.height}, {self.width}, 3) uint8, got {img.shape} {img.dtype}"
            )
        else:
            data = cv2.cvtColor(img, cv2.COLOR_RGB2YUV_I420).tobytes() if self.i420 else self._rgb_rows(img)
        with self._lock:
            pts = self._count * self._frame_ns
            self._count += 1
            self._pending_capture_ns.append(int(capture_ns))
            buf = Gst.Buffer.new_wrapped(data)
            buf.pts = pts
            buf.duration = self._frame_ns
            if self._force_key:
                self._force_key = False
                event = Gst.Structure.new_empty("GstForceKeyUnit")
                event.set_value("all-headers", True)
                self._src.send_event(Gst.Event.new_custom(Gst.EventType.CUSTOM_DOWNSTREAM, event))
            if self._src.emit("push-buffer", buf) != Gst.FlowReturn.OK:
                raise TransportError("the H.264 encoder refused a frame")
            self._pushed += 1

    def pull(self, timeout_s: float = 1.0) -> list[EncodedChunk]:
        """The access units ready, waiting up to ``timeout_s`` for the last pushed frame's."""
        with self._lock:
            out = []
            wait = int(timeout_s * 1e9) if self._pushed > self._pulled else 0
            sample = self._sink.emit("try-pull-sample", wait)
            while sample is not None:
                out.append(self._chunk(sample))
                self._pulled += 1
                sample = self._sink.emit("try-pull-sample", 0)
            return out

    def _chunk(self, sample) -> EncodedChunk:
        Gst = self._gst
        buf = sample.get_buffer()
        ok, info = buf.map(Gst.MapFlags.READ)
        try:
            data = bytes(info.data)
        finally:
            buf.unmap(info)
        capture = self._pending_capture_ns.popleft() if self._pending_capture_ns else -1
        key = not buf.has_flags(Gst.BufferFlags.DELTA_UNIT)
        return EncodedChunk(data, key, capture, self.width, self.height)

    def close(self) -> None:
        if self._pipeline is not None:
            self._pipeline.set_state(self._gst.State.NULL)
            self._pipeline = None

    def __del__(self):
        try:
            self.close()
        except Exception:
            pass
