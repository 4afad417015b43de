"""Display node: receive H.264 RTP streams, decode, and hand frames with their capture times to the view pipeline.

:class:`DisplaySource` is a teleview :class:`~teleview.sensors.Source`: ``read()`` gives :class:`Frame` objects whose
``capture_ns`` is the sender's capture time (shared clock, integer ns) and ``timing(frame)`` / ``last_timing`` give
when it was decoded here, hence its capture-to-display latency. ``stats()`` counts frames, lost packets (from the
jitter buffer), frames missing (gaps in capture time), frames without a capture time and frames the consumer was
too slow for.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections import defaultdict, deque
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from teleview.rig import Rig
from teleview.sensors import Frame, Scan, Source, StreamInfo

from . import capture_time
from .camera_node import _probe
from .gst import init
from .guard import RtpGuard
from .h264_encoder import EncodedChunk
from .keyframes import KeyframeRequester
from .pipelines import Codec, Link, decoder_desc, receiver_src_desc
from .runner import Running
from .srt_watch import SrtWatch

__all__ = ["DisplaySource", "FrameTiming", "receive_desc"]

log = logging.getLogger("teleview.transport.display")


@dataclass(frozen=True)
class FrameTiming:
    """When a frame was captured (sender, shared clock) and decoded here (ns); latency in ms."""

    camera: str
    seq: int
    capture_ns: int
    decoded_ns: int

    @property
    def latency_ms(self) -> float:
        return (self.decoded_ns - self.capture_ns) / 1e6


#: the encoded branch's caps: what a browser's WebCodecs decoder takes without a description
BYTE_STREAM_CAPS = "video/x-h264,stream-format=byte-stream,alignment=au"


def receive_desc(link: Link, codec: Codec = Codec(), passthrough: bool = False) -> str:
    """Network -> jitter buffer -> depayload -> leaky queue ``rxq`` -> decode -> I420 -> appsink ``sink``.

    The appsink holds at most 3 decoded frames; when the reader falls further behind the decoder waits and the
    leaky queue in front of it drops encoded frames beyond 10 waiting (``receiver_dropped``): the delay stays bounded
    and every loss is counted. The frames leave as I420 and become RGB in OpenCV (faster than videoconvert).

    ``passthrough``: the depayloaded H.264 access units (Annex-B, SPS/PPS before every key frame) also go to the
    appsink ``h264``, untouched, so that a consumer can forward the camera's own stream without decoding and
    encoding it again."""
    decoded = (
        f"{decoder_desc(codec)} ! video/x-raw,format=I420 "
        "! appsink name=sink emit-signals=false sync=false max-buffers=3 drop=false"
    )
    if not passthrough:
        return f"{receiver_src_desc(link)} ! {decoded}"
    return (
        # the decoder gets whole access units in avc form (fed byte-stream behind the tee, avdec_h264 put out every
        # key frame twice); the encoded branch has a parser of its own for the browser's byte-stream
        f"{receiver_src_desc(link)} ! video/x-h264,stream-format=avc,alignment=au ! tee name=t "
        "t. ! queue name=encq max-size-buffers=30 max-size-bytes=0 max-size-time=0 "
        f"! h264parse name=encparse config-interval=-1 ! {BYTE_STREAM_CAPS} "
        "! appsink name=h264 emit-signals=false sync=false max-buffers=30 drop=false "
        "t. ! queue name=decq leaky=downstream max-size-buffers=10 max-size-bytes=0 max-size-time=0 "
        f"! {decoded}"
    )


def _yuv_to_rgb_matrix(kr: float, kb: float) -> np.ndarray:
    """3x3 from limited-range (Y - 16, U - 128, V - 128) to RGB for luma weights ``kr``, ``kb``."""
    kg = 1.0 - kr - kb
    y, c = 255.0 / 219.0, 255.0 / 224.0
    return np.array(
        [
            [y, 0.0, c * 2 * (1 - kr)],
            [y, -c * 2 * (1 - kb) * kb / kg, -c * 2 * (1 - kr) * kr / kg],
            [y, c * 2 * (1 - kb), 0.0],
        ]
    )


def i420_to_rgb(data, width: int, height: int, strides=None, offsets=None, bt709: bool = False) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an I420 buffer (limited range); ``strides``/``offsets`` of the three planes as
    GStreamer lays them out (default: packed, GStreamer's layout when the width is a multiple of 8). BT.601 (SD) by
    OpenCV; ``bt709`` (GStreamer's default for HD sizes) by the BT.709 matrix in one compiled pass."""
    w, h = int(width), int(height)
    yuv = _packed_i420(data, w, h, strides, offsets)
    if bt709:
        eh, ew = yuv.shape[0] * 2 // 3, yuv.shape[1]
        chroma = yuv[eh:].reshape(2, eh // 2, ew // 2)
        rgb = np.empty((eh, ew, 3), np.uint8)
        _yuv_matrix_to_rgb(yuv[:eh], chroma[0], chroma[1], _BT709, rgb)
    else:
        rgb = cv2.cvtColor(yuv, cv2.COLOR_YUV2RGB_I420)
    return rgb if rgb.shape[:2] == (h, w) else np.ascontiguousarray(rgb[:h, :w])


#: limited-range (Y - 16, U - 128, V - 128) to RGB, BT.709, in fixed point (1 << 16)
_BT709 = np.rint(_yuv_to_rgb_matrix(0.2126, 0.0722) * 65536).astype(np.int64)


@njit(cache=True, nogil=True)
def _yuv_matrix_to_rgb(y, u, v, m, out):  # pragma: no cover - compiled
    """RGB of full-size luma ``y`` and half-size chroma ``u``, ``v`` (each chroma sample shared by its 2x2 block,
    as OpenCV does), by the 3x3 fixed-point (1 << 16) matrix ``m``, rounded and clipped."""
    h, w = y.shape
    for br in range(u.shape[0]):
        for bc in range(u.shape[1]):
            uu = np.int64(u[br, bc]) - 128
            vv = np.int64(v[br, bc]) - 128
            c0 = m[0, 1] * uu + m[0, 2] * vv + 32768
            c1 = m[1, 1] * uu + m[1, 2] * vv + 32768
            c2 = m[2, 1] * uu + m[2, 2] * vv + 32768
            for r in range(2 * br, min(2 * br + 2, h)):
                for c in range(2 * bc, min(2 * bc + 2, w)):
                    yy = m[0, 0] * (np.int64(y[r, c]) - 16)
                    x0 = (yy + c0) >> 16
                    x1 = (yy + c1) >> 16
                    x2 = (yy + c2) >> 16
                    out[r, c, 0] = 0 if x0 < 0 else (255 if x0 > 255 else x0)
                    out[r, c, 1] = 0 if x1 < 0 else (255 if x1 > 255 else x1)
                    out[r, c, 2] = 0 if x2 < 0 else (255 if x2 > 255 else x2)


def _packed_i420(data, w: int, h: int, strides=None, offsets=None) -> np.ndarray:
    """The I420 planes as OpenCV reads them: ((H' * 3 / 2), W') uint8, H' and W' the size rounded up to even; a view
    of ``data`` (read-only) when it is laid out that way already, else a copy (padded rows, odd sizes)."""
    cw, ch = (w + 1) // 2, (h + 1) // 2
    buf = np.frombuffer(data, np.uint8)
    packed = strides is None or (
        tuple(strides[:3]) == (w, cw, cw) and tuple(offsets[:3]) == (0, w * h, w * h + cw * ch)
    )
    if packed and w % 2 == 0 and h % 2 == 0:
        return buf[: w * h * 3 // 2].reshape(h * 3 // 2, w)
    if strides is None:
        strides, offsets = (w, cw, cw), (0, w * h, w * h + cw * ch)
    ew, eh = 2 * cw, 2 * ch
    yuv = np.empty((eh * 3 // 2, ew), np.uint8)
    y = np.lib.stride_tricks.as_strided(buf[offsets[0] :], (h, w), (strides[0], 1))
    yuv[:h, :w] = y
    yuv[h:eh, :w] = y[-1:]  # odd sizes: the last row and column repeated
    yuv[:eh, w:ew] = yuv[:eh, w - 1 : w]
    chroma = yuv[eh:].reshape(2, ch, cw)
    for k, plane in ((0, 1), (1, 2)):
        chroma[k] = np.lib.stride_tricks.as_strided(buf[offsets[plane] :], (ch, cw), (strides[plane], 1))
    return yuv


class DisplaySource(Source):
    """Frames of the cameras in ``inputs`` (camera name -> the link this node listens on), in arrival order.

    ``max_queue`` frames wait for ``read()``; when the consumer falls behind the oldest is dropped and counted
    (``latest_only=True`` keeps just the newest: the choice for a live viewer). ``rig``: the rig the frames belong
    to (default: an empty rig named 'display'). ``stage_log(stage, camera, capture_ns, t_ns)`` gets per-frame
    stage times ('depayloaded', 'decoded', 'delivered') when given.

    ``passthrough``: also hand each camera's H.264 access units, as they arrived, to ``on_encoded(camera, chunk)``
    (an :class:`~teleview.transport.h264_encoder.EncodedChunk`; set the callback before frames arrive), so a consumer
    can forward the stream without decoding and encoding it again; ``request_key_frame(camera)`` asks the sender
    for a key frame (RTCP PLI).
    """

    def __init__(
        self,
        inputs: dict[str, Link],
        codec: Codec = Codec(),
        *,
        rig: Rig | None = None,
        max_queue: int = 16,
        latest_only: bool = False,
        stage_log=None,
        keep_timings: int = 100_000,
        metadata=None,
        passthrough: bool = False,
    ):
        init()
        self.rig = rig if rig is not None else Rig(name="display")
        self.inputs, self.codec = dict(inputs), codec
        self._queue: queue.Queue = queue.Queue(maxsize=1 if latest_only else max_queue)
        self._stage_log = stage_log
        #: a MetadataSubscriber: the sender's frame numbers and the lidar scans (optional)
        self.metadata = metadata
        self._lock = threading.Lock()
        self._seq = defaultdict(int)
        self._timing: dict[int, FrameTiming] = {}
        self.timings: deque[FrameTiming] = deque(maxlen=keep_timings)
        self.last_timing: FrameTiming | None = None
        self.no_capture_time = defaultdict(int)
        self.consumer_dropped = defaultdict(int)
        self.receiver_dropped = defaultdict(int)
        self._closing = threading.Event()
        self._pullers: list[threading.Thread] = []
        self._pipes: dict[str, Running] = {}
        self._srt: dict[str, SrtWatch] = {}
        self._guards: dict[str, RtpGuard] = {}
        self._keyframes: dict[str, KeyframeRequester] = {}
        self.passthrough = passthrough
        self.on_encoded = None
        self.encoded_bad = defaultdict(int)
        self._vinfo: dict[str, tuple] = {}
        for cam, link in self.inputs.items():
            self._pipes[cam] = Running(
                receive_desc(link, codec, passthrough), f"display-{cam}", lambda p, c=cam: self._setup(p, c)
            )

    def _setup(self, pipeline, cam: str) -> None:
        self._guards[cam] = RtpGuard.on(pipeline)
        if self.inputs[cam].protocol == "udp":  # loss -> RTCP PLI back to the sender (SRT retransmits itself)
            self._keyframes[cam] = KeyframeRequester(
                pipeline.get_by_name("depay"),
                self._guards[cam],
                f"display-{cam}",
                bind_address=self.inputs[cam].host,
            )
        pipeline.get_by_name("rxq").connect("overrun", self._on_overrun, cam)
        t = threading.Thread(
            target=self._pull, args=(pipeline.get_by_name("sink"), cam), name=f"pull-{cam}", daemon=True
        )
        self._pullers.append(t)
        t.start()
        if self.passthrough:
            t = threading.Thread(
                target=self._pull_encoded,
                args=(pipeline.get_by_name("h264"), cam),
                name=f"pull-h264-{cam}",
                daemon=True,
            )
            self._pullers.append(t)
            t.start()
        if self.inputs[cam].protocol == "srt":
            self._srt[cam] = SrtWatch(pipeline.get_by_name("rx"), f"display-{cam}")
        if self._stage_log is not None:
            _probe(pipeline.get_by_name("depay"), "depayloaded", cam, self._stage_log, from_rtp=True)
            _probe(pipeline.get_by_name("dec"), "decoded", cam, self._stage_log, from_rtp=True)

    def _on_overrun(self, _queue, cam: str) -> None:
        self.receiver_dropped[cam] += 1
        if cam in self._keyframes:  # the decoder lost a reference frame: ask for a keyframe
            self._keyframes[cam].request("overrun")

    def _pull(self, sink, cam: str) -> None:
        while not self._closing.is_set():
            sample = sink.emit("try-pull-sample", 100_000_000)
            if sample is not None:
                try:
                    self._on_sample(sample, cam)
                except Exception as exc:  # noqa: BLE001 - one bad frame never stops the stream
                    log.warning("display %s: frame dropped: %s", cam, exc)

    def _pull_encoded(self, sink, cam: str) -> None:
        Gst = init()
        while not self._closing.is_set():
            sample = sink.emit("try-pull-sample", 100_000_000)
            if sample is None:
                continue
            buf = sample.get_buffer()
            cap = capture_time.read(buf)
            consumer = self.on_encoded
            if cap is None or consumer is None:
                self.encoded_bad[cam] += cap is None
                continue
            ok, info = buf.map(Gst.MapFlags.READ)
            if not ok:
                continue
            try:
                data = bytes(info.data)
            finally:
                buf.unmap(info)
            s = sample.get_caps().get_structure(0)
            ok_w, w = s.get_int("width")
            ok_h, h = s.get_int("height")
            key = not buf.has_flags(Gst.BufferFlags.DELTA_UNIT)
            try:
                consumer(cam, EncodedChunk(data, key, cap, w if ok_w else 0, h if ok_h else 0))
            except Exception as exc:  # noqa: BLE001 - a failing consumer never stops the stream
                log.warning("display %s: encoded chunk dropped: %s", cam, exc)

    def request_key_frame(self, cam: str) -> bool:
        """Ask ``cam``'s sender for a key frame now (RTCP PLI, rate-limited); False when none could be sent."""
        req = self._keyframes.get(cam)
        return req.request("consumer") if req is not None else False

    def _on_sample(self, sample, cam: str):
        Gst = init()
        now = time.time_ns()
        buf = sample.get_buffer()
        cap = capture_time.read(buf)
        if cap is None:
            self.no_capture_time[cam] += 1
            return
        vinfo = self._video_info(cam, sample.get_caps())
        ok, info = buf.map(Gst.MapFlags.READ)
        if not ok:
            return
        try:
            img = i420_to_rgb(info.data, *vinfo)
        finally:
            buf.unmap(info)
        meta = self.metadata.frame_meta(cam, cap) if self.metadata is not None else None
        with self._lock:
            seq = meta.seq if meta is not None else self._seq[cam]
            self._seq[cam] = seq + 1
        frame = Frame(img, cam, cap, seq)
        timing = FrameTiming(cam, seq, cap, now)
        if self._stage_log is not None:
            self._stage_log("delivered", cam, cap, now)
        with self._lock:
            self.timings.append(timing)
            self._timing[id(frame)] = timing
        while True:
            try:
                self._queue.put_nowait(frame)
                break
            except queue.Full:
                try:
                    old = self._queue.get_nowait()
                    self.consumer_dropped[old.camera] += 1
                    with self._lock:
                        self._timing.pop(id(old), None)
                except queue.Empty:
                    pass
        return

    def _video_info(self, cam: str, caps):
        """(width, height, plane strides, plane offsets, BT.709 matrix) of ``caps``, kept while ``cam``'s caps stay
        the same."""
        text = caps.to_string()
        cached = self._vinfo.get(cam)
        if cached is not None and cached[0] == text:
            return cached[1]
        from gi.repository import GstVideo

        vi = GstVideo.VideoInfo.new_from_caps(caps)
        bt709 = vi.colorimetry.matrix == GstVideo.VideoColorMatrix.BT709
        vinfo = (vi.width, vi.height, list(vi.stride[:3]), list(vi.offset[:3]), bt709)
        self._vinfo[cam] = (text, vinfo)
        return vinfo

    # -- the Source interface -------------------------------------------------------------------------------
    def read(self, timeout_s: float | None = None) -> Frame | Scan | None:
        """The next decoded frame, or lidar scan when metadata is on (blocks; ``None`` after ``timeout_s`` with
        nothing). A live source never ends."""
        if self.metadata is None:
            try:
                frame = self._queue.get(timeout=timeout_s)
            except queue.Empty:
                return None
        else:  # frames and scans: whichever comes first
            t_end = None if timeout_s is None else time.monotonic() + timeout_s
            while True:
                try:
                    return self.metadata.scans.get_nowait()
                except queue.Empty:
                    pass
                try:
                    frame = self._queue.get(timeout=0.005)
                    break
                except queue.Empty:
                    if t_end is not None and time.monotonic() >= t_end:
                        return None
        with self._lock:
            self.last_timing = self._timing.pop(id(frame), None)
        return frame

    def fetch_rig(self, timeout_s: float = 2.0) -> Rig | None:
        """Ask the camera nodes (over the metadata engine) for the rig, and use it; None when none answers."""
        if self.metadata is None:
            return None
        rig = self.metadata.rig(timeout_s)
        if rig is not None:
            self.rig = rig
        return rig

    def timing(self, frame: Frame) -> FrameTiming | None:
        """The timing of a frame still queued or just read (``last_timing`` for the latest)."""
        if (
            self.last_timing is not None
            and self.last_timing.capture_ns == frame.capture_ns
            and self.last_timing.camera == frame.camera
        ):
            return self.last_timing
        with self._lock:
            return self._timing.get(id(frame))

    def streams(self) -> list[StreamInfo]:
        return [
            StreamInfo(
                cam,
                "camera",
                self.rig.cameras[cam].rate_hz if cam in self.rig.cameras else 0.0,
                {"port": lk.port, "protocol": lk.protocol},
            )
            for cam, lk in self.inputs.items()
        ]

    def close(self) -> None:
        if self.metadata is not None:
            self.metadata.close()
        self._closing.set()
        for t in self._pullers:
            t.join(timeout=1)
        for w in self._srt.values():
            w.stop()
        for p in self._pipes.values():
            p.stop()
        self._pipes.clear()
        for k in self._keyframes.values():
            k.close()

    # -- health -----------------------------------------------------------------------------------------------
    def lost_packets(self, cam: str) -> int:
        """Packets the jitter buffer declared lost on this camera's stream."""
        pipe = self._pipes.get(cam)
        if pipe is None:
            return 0
        st = pipe.element("jb").get_property("stats")
        return int(st.get_value("num-lost") or 0)

    def stats(self) -> dict:
        """Per camera: frames, latency median/p99 (ms), lost packets, frames missing by capture-time gaps."""
        with self._lock:
            by_cam = defaultdict(list)
            for t in self.timings:
                by_cam[t.camera].append(t)
        out = {}
        for cam in self.inputs:
            ts = by_cam.get(cam, [])
            lat = np.array([t.latency_ms for t in ts]) if ts else np.zeros(0)
            out[cam] = {
                "frames": len(ts),
                "latency_ms_median": float(np.median(lat)) if lat.size else None,
                "latency_ms_p99": float(np.percentile(lat, 99)) if lat.size else None,
                "lost_packets": self.lost_packets(cam),
                "frames_missing": frames_missing([t.capture_ns for t in ts]),
                "no_capture_time": self.no_capture_time[cam],
                "consumer_dropped": self.consumer_dropped[cam],
                "receiver_dropped": self.receiver_dropped[cam],
                "stream_warnings": sum(self._pipes[cam].warnings.values()) if cam in self._pipes else 0,
                "bad_packets": dict(self._guards[cam].counts) if cam in self._guards else {},
                # RTCP PLI sent to the sender: sent, suppressed (rate limit), no_sender, reasons
                "keyframe_requests": self._keyframes[cam].stats() if cam in self._keyframes else None,
                "srt_callers": self._srt[cam].connected if cam in self._srt else None,
                "metadata_received": self.metadata.received if self.metadata is not None else None,
                "errors": list(self._pipes[cam].errors) if cam in self._pipes else [],
            }
        return out


def frames_missing(capture_ns: list[int]) -> int:
    """Frames that never arrived, from gaps in the capture times (period = median interval)."""
    if len(capture_ns) < 3:
        return 0
    c = np.sort(np.asarray(capture_ns, np.int64))
    d = np.diff(c)
    period = float(np.median(d))
    if period <= 0:
        return 0
    return int(np.sum(np.maximum(np.round(d / period) - 1, 0)))
