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

import numpy as np

from teleview.rig import Rig
from teleview.sensors import Frame, Scan, Source, StreamInfo

from . import capture_time
from .camera_node import _probe
from .gst import init
from .guard import RtpGuard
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


def receive_desc(link: Link, codec: Codec = Codec()) -> str:
    """Network -> jitter buffer -> depayload -> leaky queue ``rxq`` -> decode -> RGB -> appsink ``sink``.

    The appsink holds at most 3 decoded frames; when the reader falls further behind the decoder waits and the
    leaky queue in front of it drops encoded frames beyond 5 waiting (200 ms at 25 fps; ``receiver_dropped``): the delay
    stays bounded and every loss is counted."""
    return (
        f"{receiver_src_desc(link)} ! {decoder_desc(codec)} ! videoconvert ! video/x-raw,format=RGB "
        "! appsink name=sink emit-signals=false sync=false max-buffers=3 drop=false"
    )


class DisplaySource(Source):
    """Frames of the cameras in ``inputs`` (camera name -> the link this node listens on), in arrival order.

    ``max_queue`` frames wait for ``read()``; when the consumer falls behind the oldest is dropped and counted
    (``latest_only=True`` keeps just the newest: the choice for a live viewer). ``rig``: the rig the frames belong
    to (default: an empty rig named 'display'). ``stage_log(stage, camera, capture_ns, t_ns)`` gets per-frame
    stage times ('depayloaded', 'decoded', 'delivered') when given.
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
        for cam, link in self.inputs.items():
            self._pipes[cam] = Running(
                receive_desc(link, codec), f"display-{cam}", lambda p, c=cam: self._setup(p, c)
            )

    def _setup(self, pipeline, cam: str) -> None:
        self._guards[cam] = RtpGuard.on(pipeline)
        if self.inputs[cam].protocol == "udp":  # loss -> RTCP PLI back to the sender (SRT retransmits itself)
            self._keyframes[cam] = KeyframeRequester(
                pipeline.get_by_name("depay"), self._guards[cam], f"display-{cam}"
            )
        pipeline.get_by_name("rxq").connect("overrun", self._on_overrun, cam)
        t = threading.Thread(
            target=self._pull, args=(pipeline.get_by_name("sink"), cam), name=f"pull-{cam}", daemon=True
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

    def _on_sample(self, sample, cam: str):
        Gst = init()
        now = time.time_ns()
        buf = sample.get_buffer()
        cap = capture_time.read(buf)
        if cap is None:
            self.no_capture_time[cam] += 1
            return
        s = sample.get_caps().get_structure(0)
        w, h = s.get_value("width"), s.get_value("height")
        ok, info = buf.map(Gst.MapFlags.READ)
        if not ok:
            return
        try:
            stride = len(info.data) // h if h else 0
            arr = np.frombuffer(info.data, np.uint8, count=stride * h).reshape(h, stride)[:, : w * 3]
            img = arr.reshape(h, w, 3).copy()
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
