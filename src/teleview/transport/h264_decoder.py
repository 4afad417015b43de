"""A synchronous H.264 decoder (GStreamer h264parse and avdec_h264 behind appsrc/appsink) for recordings.

Access units in: Annex-B byte-stream H.264, one frame each, as a recording stores them (``foxglove.CompressedVideo``:
no B-frames, SPS and PPS before every key frame). Images out: (H, W, 3) uint8 RGB, one per access unit, in order.
The decoder joins at the first key frame (units before it give ``None``) and follows a change of image size at a
key frame with new parameter sets.

Colour: :func:`rgb_to_i420` and :func:`i420_to_rgb_linear` are one matched pair (BT.601, limited range, chroma
averaged over each 2x2 block and interpolated back linearly), about 2 dB closer to the source on detailed images
than OpenCV's I420 conversions, which pick and repeat chroma samples. A recording encodes with the first and the
decoder converts BT.601 streams with the second.
"""

from __future__ import annotations

import threading

import numpy as np

from .gst import TransportError, init

__all__ = ["H264Decoder", "rgb_to_i420", "i420_to_rgb_linear"]

# BT.601 limited range: (Y, Cb, Cr) = M @ (R, G, B) + (16, 128, 128), R, G, B in 0..255
_YCC_FROM_RGB = np.array(
    [[0.256788, 0.504129, 0.097906], [-0.148223, -0.290993, 0.439216], [0.439216, -0.367788, -0.071427]],
    np.float32,
)
_RGB_FROM_YCC = np.linalg.inv(_YCC_FROM_RGB.astype(np.float64)).astype(np.float32)
_YCC_OFFSET = np.array([16.0, 128.0, 128.0], np.float32)


def rgb_to_i420(rgb: np.ndarray) -> np.ndarray:
    """Packed I420 planes, ((H * 3 / 2), W) uint8, of an (H, W, 3) uint8 RGB image with even sides."""
    import cv2

    h, w = rgb.shape[:2]
    ycc = cv2.transform(rgb.astype(np.float32), _YCC_FROM_RGB) + _YCC_OFFSET
    out = np.empty((h * 3 // 2, w), np.uint8)
    out[:h] = np.clip(np.rint(ycc[:, :, 0]), 0, 255)
    chroma = cv2.resize(ycc[:, :, 1:], (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    planes = out[h:].reshape(2, h // 2, w // 2)
    planes[0] = np.clip(np.rint(chroma[:, :, 0]), 0, 255)
    planes[1] = np.clip(np.rint(chroma[:, :, 1]), 0, 255)
    return out


def i420_to_rgb_linear(yuv: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W, 3) uint8 RGB from packed I420 planes ((H' * 3 / 2), W'), H' and W' the size rounded up to even."""
    import cv2

    eh, ew = yuv.shape[0] * 2 // 3, yuv.shape[1]
    planes = yuv[eh:].reshape(2, eh // 2, ew // 2)
    chroma = np.dstack([planes[0], planes[1]]).astype(np.float32)
    ycc = np.empty((eh, ew, 3), np.float32)
    ycc[:, :, 0] = yuv[:eh]
    ycc[:, :, 1:] = cv2.resize(chroma, (ew, eh), interpolation=cv2.INTER_LINEAR)
    rgb = cv2.transform(ycc - _YCC_OFFSET, _RGB_FROM_YCC)
    return np.clip(np.rint(rgb[:height, :width]), 0, 255).astype(np.uint8)


class H264Decoder:
    """Decode H.264 access units one at a time (slice threading only, so each unit gives its frame at once)."""

    def __init__(self, timeout_s: float = 2.0) -> None:
        Gst = init()
        desc = (
            "appsrc name=src is-live=false format=time do-timestamp=false block=true "
            "caps=video/x-h264,stream-format=byte-stream,alignment=au "
            "! h264parse ! avdec_h264 thread-type=slice max-threads=2 ! video/x-raw,format=I420 "
            "! appsink name=sink sync=false emit-signals=false max-buffers=8 drop=false"
        )
        try:
            self._pipeline = Gst.parse_launch(desc)
        except Exception as exc:  # noqa: BLE001 - GLib.Error names the element
            raise TransportError(
                f"cannot build the H.264 decoder pipeline ({exc}); is gstreamer1.0-libav installed?"
            ) from exc
        self._gst = Gst
        self._src = self._pipeline.get_by_name("src")
        self._sink = self._pipeline.get_by_name("sink")
        self._lock = threading.Lock()
        self._timeout_ns = int(timeout_s * 1e9)
        self._count = 0
        self._started = False
        self._caps_key = None
        self._layout = None
        if self._pipeline.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            raise TransportError("the H.264 decoder pipeline failed to start")

    @staticmethod
    def is_key_frame(data: bytes) -> bool:
        """True when the Annex-B access unit holds an IDR slice (NAL type 5): a decoder can start there."""
        buf = bytes(data)
        pos = buf.find(b"\x00\x00\x01")
        while 0 <= pos < len(buf) - 3:
            if buf[pos + 3] & 0x1F == 5:
                return True
            pos = buf.find(b"\x00\x00\x01", pos + 3)
        return False

    def decode(self, data: bytes) -> np.ndarray | None:
        """The RGB image of one access unit; ``None`` for units before the first key frame. Raises
        :class:`TransportError` when the decoder gives no image for a unit (damaged data)."""
        Gst = self._gst
        with self._lock:
            if not self._started:
                if not self.is_key_frame(data):
                    return None
                self._started = True
            buf = Gst.Buffer.new_wrapped(bytes(data))
            buf.pts = self._count * 40_000_000
            self._count += 1
            if self._src.emit("push-buffer", buf) != Gst.FlowReturn.OK:
                raise TransportError("the H.264 decoder refused an access unit")
            sample = self._sink.emit("try-pull-sample", self._timeout_ns)
            if sample is None:
                raise TransportError(f"the H.264 decoder gave no image for access unit {self._count}")
            return self._image(sample)

    def _image(self, sample) -> np.ndarray:
        from gi.repository import GstVideo

        from .display_node import _packed_i420, i420_to_rgb

        caps = sample.get_caps()
        key = caps.to_string()
        if key != self._caps_key:
            vi = GstVideo.VideoInfo.new_from_caps(caps)
            bt709 = vi.colorimetry.matrix == GstVideo.VideoColorMatrix.BT709
            self._layout = (vi.width, vi.height, list(vi.stride[:3]), list(vi.offset[:3]), bt709)
            self._caps_key = key
        w, h, strides, offsets, bt709 = self._layout
        buf = sample.get_buffer()
        ok, info = buf.map(self._gst.MapFlags.READ)
        if not ok:  # pragma: no cover - a decoded buffer always maps
            raise TransportError("cannot read a decoded frame")
        try:
            if bt709:
                return i420_to_rgb(bytes(info.data), w, h, strides, offsets, bt709=True)
            return i420_to_rgb_linear(_packed_i420(bytes(info.data), w, h, strides, offsets), w, h)
        finally:
            buf.unmap(info)

    def close(self) -> None:
        if self._pipeline is not None:
            self._pipeline.set_state(self._gst.State.NULL)
            self._pipeline = None

    def __del__(self):
        try:
            self.close()
        except Exception:  # noqa: BLE001 - interpreter shutdown
            pass
