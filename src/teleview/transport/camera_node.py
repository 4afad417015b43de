"""Camera node: any teleview Source in, one H.264 RTP stream per camera out, capture time in every packet.

Each camera gets its own pipeline (appsrc -> encoder -> payloader -> network), built at its first frame when the
image size is known, so encoders run in parallel threads whatever the number of cameras.

Clock: the capture time sent is on the shared clock the display reads (the hosts' realtime clock, synchronised by
NTP or PTP across machines). A live source already stamps that clock; a recording or the simulator (capture times
starting near 0) is replayed in real time and shifted by ``clock_offset_ns`` (sent = source capture_ns + offset),
the same shift for every camera of the node so their frames stay in sync.
"""

from __future__ import annotations

import logging
import threading
import time
from collections import defaultdict

import numpy as np

from teleview.sensors import Frame, Source

from . import capture_time
from .addresses import sender_address
from .gst import init
from .keyframes import FeedbackSocket, force_keyframe
from .pipelines import Codec, Link, add_capture_time_extension, sender_desc
from .runner import Running

__all__ = ["CameraNode"]

log = logging.getLogger("teleview.transport.camera")

#: a source whose first capture time is within this of the realtime clock is taken to be live on that clock
LIVE_WINDOW_NS = 10_000_000_000
#: frames waiting for the encoder beyond which new frames are dropped (and counted)
MAX_PENDING = 3


class CameraNode:
    """Send the frames of ``source`` for the cameras in ``outputs`` (camera name -> links to its receivers).

    ``clock``: 'auto' (live if the first capture time is near the realtime clock, else replay), 'live' (send at
    once, no shift), 'replay' (pace to capture times, shift to now). ``stage_log(stage, camera, capture_ns, t_ns)``
    is called from a probe after the encoder (stage 'encoded') when given, for per-frame latency breakdowns.
    ``bind_address``: the local address its sockets bind to (its host's address in a topology); None: the address
    this machine sends to the receivers from (127.0.0.1 when they are on loopback).
    """

    def __init__(
        self,
        source: Source,
        outputs: dict[str, list[Link]],
        codec: Codec = Codec(),
        *,
        clock: str = "auto",
        name: str = "camera",
        stage_log=None,
        metadata=None,
        processing=None,
        bind_address: str | None = None,
    ):
        if clock not in ("auto", "live", "replay"):
            raise ValueError(f"clock must be 'auto', 'live' or 'replay', got {clock!r}")
        self.source, self.outputs, self.codec = source, dict(outputs), codec
        self.clock, self.name, self.stage_log = clock, name, stage_log
        #: a MetadataPublisher: per-frame metadata and the source's lidar scans go out with it (optional)
        self.metadata = metadata
        self.bind_address = bind_address
        self.scans_sent = 0
        #: near-camera processing (undistort, scale) before the encoder (a processing.Processing, optional)
        self.processing = processing
        self._processors: dict = {}
        self.clock_offset_ns: int | None = None
        self._replay_wall0 = None
        self._pipes: dict[str, Running] = {}
        #: per camera: the socket its RTP goes out from, where receivers' keyframe requests come back (UDP only)
        self._feedback: dict[str, FeedbackSocket] = {}
        self._sizes: dict[str, tuple[int, int]] = {}
        self._formats: dict[str, str] = {}
        self._pts0: int | None = None
        self.sent = defaultdict(int)
        self.dropped = defaultdict(int)
        self._stop = threading.Event()
        self._thread: threading.Thread | None = None
        self.errors: list[str] = []

    # -- running ----------------------------------------------------------------------------------------------
    def start(self) -> CameraNode:
        init()
        self._thread = threading.Thread(target=self._loop, name=f"camera-{self.name}", daemon=True)
        self._thread.start()
        return self

    def wait(self, timeout_s: float | None = None) -> bool:
        """Block until the source ends (True) or the timeout passes (False)."""
        if self._thread is None:
            return True
        self._thread.join(timeout_s)
        return not self._thread.is_alive()

    def stop(self) -> None:
        self._stop.set()
        if self._thread is not None:
            self._thread.join(timeout=3)
        for p in self._pipes.values():
            p.stop(drain_from="src")  # frames already captured still go out
        self._pipes.clear()
        for fb in self._feedback.values():
            fb.close()
        if self.metadata is not None:
            self.metadata.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def stats(self) -> dict:
        return {
            "node": self.name,
            "sent": dict(self.sent),
            "dropped": dict(self.dropped),
            "clock_offset_ns": self.clock_offset_ns,
            "scans_sent": self.scans_sent,
            # RTCP keyframe requests per camera: received, honoured (keyframes forced), rate_limited, ...
            "keyframe_requests": {cam: dict(fb.counts) for cam, fb in self._feedback.items()},
            "errors": [e for p in self._pipes.values() for e in p.errors] + self.errors,
            "warnings": {
                f"{p.name}/{el}": {"count": n, "last": p.last_warning.get(el, "")}
                for p in self._pipes.values()
                for el, n in p.warnings.items()
            },
        }

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                sample = self.source.read(timeout_s=0.2)
            except Exception as exc:  # a source that fails ends the node's input, not the process
                self.errors.append(f"source: {exc}")
                log.error("%s: source failed: %s", self.name, exc)
                return
            if sample is None:
                if self.source.finished:
                    return
                continue
            if isinstance(sample, Frame):
                if sample.camera in self.outputs:
                    try:
                        sample = self._process(sample)
                    except ValueError as exc:  # a frame the processing cannot take: drop and count
                        self.dropped[sample.camera] += 1
                        log.warning(
                            "%s: frame %d of %s dropped: %s", self.name, sample.seq, sample.camera, exc
                        )
                        continue
                    self.push(sample)
            elif self.metadata is not None:  # a lidar scan, onto the same shared clock as the frames
                shift = self.clock_offset_ns if self.clock_offset_ns is not None else 0
                try:
                    self.metadata.publish_scan(sample, shift)
                    self.scans_sent += 1
                except Exception as exc:  # noqa: BLE001 - metadata trouble never stops video
                    log.warning("%s: scan %d not sent: %s", self.name, sample.seq, exc)

    def _process(self, frame: Frame) -> Frame:
        if self.processing is None or not self.processing.active:
            return frame
        proc = self._processors.get(frame.camera)
        if proc is None:
            from .processing import Processor

            rig = getattr(self.source, "rig", None)
            model = (
                rig.cameras[frame.camera].model if rig is not None and frame.camera in rig.cameras else None
            )
            proc = self._processors[frame.camera] = Processor(self.processing, model)
        return proc(frame)

    # -- one frame --------------------------------------------------------------------------------------------
    def _shift(self, capture_ns: int) -> int:
        if self.clock_offset_ns is None:
            live = self.clock == "live" or (
                self.clock == "auto" and abs(capture_ns - time.time_ns()) < LIVE_WINDOW_NS
            )
            self.clock_offset_ns = 0 if live else time.time_ns() - capture_ns
            self._replay_wall0 = None if live else capture_ns
        sent_ns = capture_ns + self.clock_offset_ns
        if self._replay_wall0 is not None:  # replay: wait for the frame's moment on the shared clock
            wait_s = (sent_ns - time.time_ns()) / 1e9
            if wait_s > 0:
                self._stop.wait(wait_s)
        return sent_ns

    def push(self, frame: Frame) -> None:
        """Encode and send one frame now (its capture time shifted onto the shared clock)."""
        Gst = init()
        sent_ns = self._shift(frame.capture_ns)
        cam = frame.camera
        size = (frame.width, frame.height)
        pipe = self._pipes.get(cam)
        if pipe is None:
            pipe = self._open(cam, size)
        if self._sizes[cam] != size:
            self.dropped[cam] += 1
            log.warning(
                "%s: frame %d of %s is %dx%d, stream is %dx%d: dropped",
                self.name,
                frame.seq,
                cam,
                *size,
                *self._sizes[cam],
            )
            return
        appsrc = pipe.element("src")
        if appsrc.get_property("current-level-buffers") >= MAX_PENDING:
            # the encoder is behind: drop (and count) rather than let latency grow
            self.dropped[cam] += 1
            return
        if self._pts0 is None:
            self._pts0 = sent_ns
        buf = Gst.Buffer.new_wrapped(self._raw(frame.image, cam))
        buf.pts = max(sent_ns - self._pts0, 0)
        buf.duration = Gst.CLOCK_TIME_NONE
        capture_time.stamp(buf, sent_ns)
        ret = appsrc.emit("push-buffer", buf)
        if ret == Gst.FlowReturn.OK:
            self.sent[cam] += 1
            if self.metadata is not None:
                from .metadata import FrameMeta

                try:
                    self.metadata.publish_frame(FrameMeta(cam, frame.seq, sent_ns, frame.capture_ns))
                except Exception as exc:  # noqa: BLE001
                    log.warning("%s: metadata of frame %d not sent: %s", self.name, frame.seq, exc)
        else:
            self.dropped[cam] += 1

    def _raw(self, img, cam: str) -> bytes:
        """The bytes the appsrc of ``cam`` takes: I420 converted by OpenCV when the stream is I420, else RGB."""
        if self._formats.get(cam) == "I420":
            import cv2

            return cv2.cvtColor(img, cv2.COLOR_RGB2YUV_I420).tobytes()
        h, w = img.shape[:2]
        stride = (w * 3 + 3) // 4 * 4  # GStreamer's RGB rows start on 4-byte boundaries
        if stride == w * 3:
            return img.tobytes()
        padded = np.zeros((h, stride), np.uint8)
        padded[:, : w * 3] = img.reshape(h, w * 3)
        return padded.tobytes()

    def _open(self, cam: str, size: tuple[int, int]) -> Running:
        spec = self.source.rig.cameras.get(cam) if getattr(self.source, "rig", None) else None
        fps = spec.rate_hz if spec is not None else 25.0
        # OpenCV's RGB -> I420 (BT.601, limited range) is faster than videoconvert's and halves the bytes handed
        # over; GStreamer's I420 layout is packed (as OpenCV writes it) when the width is a multiple of 8
        fmt = "I420" if size[0] % 8 == 0 and size[1] % 2 == 0 else "RGB"
        self._formats[cam] = fmt
        bind = sender_address(self.bind_address, [lk.host for lk in self.outputs[cam]])
        desc = sender_desc(
            self.codec, self.outputs[cam], width=size[0], height=size[1], fps=fps, raw_format=fmt, bind=bind
        )

        def setup(pipeline):
            add_capture_time_extension(pipeline)
            net = pipeline.get_by_name("net")
            if net is not None:  # RTP over UDP: receivers' keyframe requests come back to its socket
                fb = FeedbackSocket(
                    f"{self.name}-{cam}",
                    lambda: force_keyframe(pipeline.get_by_name("enc")),
                    ssrc=lambda: rtp_ssrc(pipeline.get_by_name("pay")),
                    bind_address=bind,
                )
                fb.attach(net)
                self._feedback[cam] = fb
            if self.stage_log is not None:
                _probe(pipeline.get_by_name("enc"), "encoded", cam, self.stage_log)

        pipe = Running(desc, f"{self.name}-{cam}", setup)
        self._pipes[cam] = pipe
        self._sizes[cam] = size
        log.info(
            "%s: %s %dx%d @ %g fps -> %s",
            self.name,
            cam,
            *size,
            fps,
            ", ".join(f"{lk.protocol}://{lk.host}:{lk.port}" for lk in self.outputs[cam]),
        )
        return pipe


def rtp_ssrc(payloader) -> int | None:
    """The SSRC a running RTP payloader stamps (None before its first packet)."""
    st = payloader.get_property("stats")
    v = st.get_value("ssrc") if st is not None else None
    return int(v) if v is not None else None


def _probe(element, stage: str, camera: str, stage_log, *, pad: str = "src", from_rtp: bool = False) -> None:
    """Call ``stage_log(stage, camera, capture_ns, now_ns)`` for every buffer leaving ``element``."""
    Gst = init()

    def cb(_pad, info):
        buf = info.get_buffer()
        if buf is not None:
            cap = capture_time.read(buf, from_rtp=from_rtp)
            if cap is not None:
                stage_log(stage, camera, cap, time.time_ns())
        return Gst.PadProbeReturn.OK

    element.get_static_pad(pad).add_probe(Gst.PadProbeType.BUFFER, cb)
