"""A live camera from any GStreamer source description, as a teleview :class:`~teleview.sensors.Source`.

The description (``videotestsrc``, ``v4l2src device=/dev/video0``, ``rtspsrc location=... ! decodebin``, any
source element chain) is followed by ``videoconvert ! video/x-raw,format=RGB ! appsink``. Frames are pulled from
the appsink's streaming thread into a queue of ``max_buffers`` (a live viewer wants the newest frame, so the
oldest is dropped and counted when the consumer falls behind).

Time: the pipeline runs on GStreamer's system clock set to ``CLOCK_REALTIME``, so clock time is Unix-epoch ns.
A frame's ``capture_ns`` is ``base_time + running_time(PTS)``: the clock time the source stamped on the buffer
(for a live source such as ``v4l2src`` this is when the frame was captured; for a non-live one such as
``videotestsrc`` it is when the frame is due), plus the camera's ``clock_offset_ns`` from the rig. A buffer with
no PTS gets its arrival time on the same clock. ``seq`` counts the buffers that reached the sink, so a gap in
``seq`` is a dropped frame.
"""

from __future__ import annotations

import collections
import math
import threading
import time

import numpy as np

from teleview.errors import UserError
from teleview.geometry import CameraModel
from teleview.rig import CameraSpec, Rig
from teleview.sensors import Frame, Source, StreamInfo

__all__ = ["GstCameraSource", "GstSourceError", "nominal_camera"]

_SINK_NAME = "teleview_sink"


class GstSourceError(UserError, RuntimeError):
    """A GStreamer pipeline could not be built, did not start, or failed while running (names the pipeline)."""


def _gst():
    try:
        import gi

        gi.require_version("Gst", "1.0")
        gi.require_version("GstApp", "1.0")
        from gi.repository import GLib, Gst, GstApp  # noqa: F401
    except (ImportError, ValueError) as exc:  # pragma: no cover - depends on the machine
        raise GstSourceError(
            f"GStreamer bindings are not available ({exc}); install gir1.2-gstreamer-1.0 and PyGObject"
        ) from exc
    if not Gst.is_initialized():
        Gst.init(None)
    return Gst, GLib


def nominal_camera(name: str, width: int, height: int, hfov_deg: float = 60.0) -> CameraModel:
    """A placeholder pinhole (``hfov_deg`` horizontal field of view, centred, no distortion) for an uncalibrated
    camera. Pass a calibrated rig for real geometry."""
    fx = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[fx, 0, (width - 1) / 2], [0, fx, (height - 1) / 2], [0, 0, 1]], dtype=np.float64)
    return CameraModel(name=name, width=width, height=height, K=k)


class GstCameraSource(Source):
    """Frames from a GStreamer source description.

    ``description`` is everything before the conversion to RGB, e.g. ``"videotestsrc pattern=ball ! video/x-raw,
    width=320,height=240,framerate=30/1"``. ``camera_name`` names the camera in the rig; with ``rig=None`` the rig
    holds one uncalibrated camera (:func:`nominal_camera`, ``calibrated`` is False). With a rig, the camera must be
    in it and its image size must match what the pipeline delivers. ``sync=True`` lets the sink pace a non-live
    source at its frame rate. ``duration_s``/``max_frames`` end the source after that much (``finished``).
    """

    def __init__(
        self,
        description: str,
        camera_name: str = "camera",
        rig: Rig | None = None,
        *,
        max_buffers: int = 2,
        sync: bool = True,
        start_timeout_s: float = 10.0,
        max_frames: int | None = None,
    ) -> None:
        Gst, GLib = _gst()
        self._Gst = Gst
        self.description = description
        self.camera_name = camera_name
        self.max_frames = max_frames
        self._queue: collections.deque = collections.deque()
        self._max_buffers = max(1, int(max_buffers))
        self._cond = threading.Condition()
        self._arrived = 0
        self.delivered = 0
        #: frames dropped because the consumer fell behind (the queue held ``max_buffers``)
        self.dropped = 0
        self._eos = False
        self._error: str | None = None
        self._caps_size: tuple[int, int] | None = None
        self._caps_rate_hz: float = 0.0
        self._closed = False

        text = (
            f"{description} ! videoconvert ! video/x-raw,format=RGB ! "
            f"appsink name={_SINK_NAME} emit-signals=true drop=true max-buffers={self._max_buffers} "
            f"sync={'true' if sync else 'false'}"
        )
        try:
            self._pipeline = Gst.parse_launch(text)
        except GLib.Error as exc:
            raise GstSourceError(
                f"GStreamer pipeline {description!r} could not be built: {exc.message}"
            ) from None
        self._sink = self._pipeline.get_by_name(_SINK_NAME)
        if self._sink is None:  # pragma: no cover - parse_launch always names it
            raise GstSourceError(f"GStreamer pipeline {description!r}: appsink missing")
        clock = Gst.SystemClock.obtain()
        clock.set_property("clock-type", Gst.ClockType.REALTIME)
        self._pipeline.use_clock(clock)
        self._clock = clock
        self._sink.connect("new-sample", self._on_sample)
        self._sink.connect("eos", self._on_eos)

        ret = self._pipeline.set_state(Gst.State.PLAYING)
        if ret == Gst.StateChangeReturn.FAILURE:
            err = self._bus_error() or "state change to PLAYING failed"
            self._teardown()
            raise GstSourceError(f"GStreamer pipeline {description!r} did not start: {err}")
        deadline = time.monotonic() + start_timeout_s
        with self._cond:
            while self._caps_size is None and self._error is None and not self._eos:
                self._poll_bus()
                if self._error is not None:
                    break
                left = deadline - time.monotonic()
                if left <= 0:
                    break
                self._cond.wait(min(left, 0.05))
        if self._caps_size is None:
            self._poll_bus()
            why = self._error or ("end of stream before the first frame" if self._eos else None)
            why = why or f"no frame within {start_timeout_s:g} s"
            self._teardown()
            raise GstSourceError(f"GStreamer pipeline {description!r} did not start: {why}")

        width, height = self._caps_size
        if rig is None:
            self.calibrated = False
            spec = CameraSpec(nominal_camera(camera_name, width, height), rate_hz=self._caps_rate_hz or 30.0)
            rig = Rig(name="gst", cameras={camera_name: spec})
        else:
            self.calibrated = True
            if camera_name not in rig.cameras:
                self._teardown()
                raise GstSourceError(
                    f"GStreamer pipeline {description!r}: camera {camera_name!r} is not in rig {rig.name!r} "
                    f"(it has {sorted(rig.cameras)})"
                )
            cam = rig.camera(camera_name)
            if (cam.width, cam.height) != (width, height):
                self._teardown()
                raise GstSourceError(
                    f"GStreamer pipeline {description!r} delivers {width}x{height} but camera {camera_name!r} "
                    f"of rig {rig.name!r} is calibrated for {cam.width}x{cam.height}"
                )
        self.rig = rig
        self._offset_ns = int(rig.cameras[camera_name].clock_offset_ns)

    # -- streaming thread --------------------------------------------------------------------------------------
    def _on_sample(self, sink) -> object:
        Gst = self._Gst
        sample = sink.emit("pull-sample")
        if sample is None:
            return Gst.FlowReturn.OK
        arrival_ns = int(self._clock.get_time())
        buf = sample.get_buffer()
        caps = sample.get_caps()
        s = caps.get_structure(0)
        width, height = s.get_value("width"), s.get_value("height")
        ok, num, den = s.get_fraction("framerate")
        ok_map, info = buf.map(Gst.MapFlags.READ)
        if not ok_map:  # a buffer we cannot read: count it as dropped, go on
            with self._cond:
                self._arrived += 1
                self.dropped += 1
            return Gst.FlowReturn.OK
        try:
            stride = (width * 3 + 3) & ~3  # GStreamer pads RGB rows to 4 bytes
            raw = np.frombuffer(info.data, dtype=np.uint8)
            if raw.size >= stride * height and stride != width * 3:
                img = (
                    raw[: stride * height]
                    .reshape(height, stride)[:, : width * 3]
                    .reshape(height, width, 3)
                    .copy()
                )
            else:
                img = raw[: width * height * 3].reshape(height, width, 3).copy()
        finally:
            buf.unmap(info)
        pts = buf.pts
        if pts != Gst.CLOCK_TIME_NONE:
            segment = sample.get_segment()
            running = segment.to_running_time(Gst.Format.TIME, pts) if segment is not None else pts
            if running == Gst.CLOCK_TIME_NONE or running is None or running < 0:
                running = pts
            capture_ns = int(self._pipeline.get_base_time()) + int(running)
        else:
            capture_ns = arrival_ns
        with self._cond:
            if self._caps_size is None:
                self._caps_size = (int(width), int(height))
                self._caps_rate_hz = float(num) / den if ok and den else 0.0
            seq = self._arrived
            self._arrived += 1
            if len(self._queue) >= self._max_buffers:
                self._queue.popleft()
                self.dropped += 1
            self._queue.append((img, capture_ns, seq))
            self._cond.notify_all()
        return Gst.FlowReturn.OK

    def _on_eos(self, sink) -> None:
        with self._cond:
            self._eos = True
            self._cond.notify_all()

    # -- bus -----------------------------------------------------------------------------------------------------
    def _bus_error(self) -> str | None:
        self._poll_bus()
        return self._error

    def _poll_bus(self) -> None:
        Gst = self._Gst
        if self._pipeline is None:
            return
        bus = self._pipeline.get_bus()
        while True:
            msg = bus.pop_filtered(Gst.MessageType.ERROR | Gst.MessageType.EOS)
            if msg is None:
                return
            if msg.type == Gst.MessageType.ERROR:
                err, debug = msg.parse_error()
                src = msg.src.get_name() if msg.src is not None else "?"
                self._error = f"{src}: {err.message}" + (f" ({debug.splitlines()[-1]})" if debug else "")
            elif msg.type == Gst.MessageType.EOS:
                self._eos = True

    # -- Source ----------------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        w, h = self._caps_size or (0, 0)
        rate = self._caps_rate_hz or self.rig.cameras[self.camera_name].rate_hz
        return [
            StreamInfo(
                self.camera_name, "camera", rate, {"width": w, "height": h, "pipeline": self.description}
            )
        ]

    def read(self, timeout_s: float | None = None) -> Frame | None:
        if self.finished:
            return None
        if self.max_frames is not None and self.delivered >= self.max_frames:
            self.finished = True
            return None
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._queue:
                self._poll_bus()
                if self._error is not None:
                    raise GstSourceError(f"GStreamer pipeline {self.description!r} failed: {self._error}")
                if self._eos or self._closed:
                    self.finished = True
                    return None
                wait = 0.1 if deadline is None else min(0.1, deadline - time.monotonic())
                if wait <= 0:
                    return None
                self._cond.wait(wait)
            img, capture_ns, seq = self._queue.popleft()
        self.delivered += 1
        return Frame(img, self.camera_name, capture_ns + self._offset_ns, seq)

    @property
    def arrived(self) -> int:
        """Buffers that reached the sink so far."""
        return self._arrived

    def _teardown(self) -> None:
        if getattr(self, "_pipeline", None) is not None:
            self._pipeline.set_state(self._Gst.State.NULL)
            self._pipeline = None

    def close(self) -> None:
        if self._closed:
            return
        self._closed = True
        with self._cond:
            self._cond.notify_all()
        self._teardown()
        self.finished = True
