"""Log any Source to Rerun: the rig (pinholes, transforms), camera images and lidar scans in their frames.

Entity tree (all in the rig frame, which is logged as FLU: x forward, y left, z up)::

    rig                          rr.ViewCoordinates.FLU (static)
    rig/<camera>                 rr.Transform3D rig_from_camera (static)
    rig/<camera>/image           rr.Pinhole(K, resolution, camera_xyz=RDF) (static) + rr.EncodedImage per frame
    rig/<lidar>                  rr.Transform3D rig_from_lidar + rr.ViewCoordinates.FLU (static)
    rig/<lidar>/points           rr.Points3D in the lidar frame per scan, coloured by range or intensity
    rig/occluders/<box>          rr.Boxes3D (static)

Time: the ``capture_time`` timeline carries each sample's ``capture_ns``; a source whose first capture time is past
2001 (a live camera on the Unix-epoch clock) gets a timestamp timeline, any other (the sim's rig clock from 0, a
recording) a duration timeline, in nanoseconds either way. Rerun's pinhole is ideal: images keep their lens
distortion, so near the image edges a distorted camera's points and pixels part by the distortion.

The sink is chosen at the edge (:func:`open_recording`): an .rrd file, a spawned viewer, a gRPC server, or several.
"""

from __future__ import annotations

import os
import shutil
import sys
import time
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.errors import UserError
from teleview.rig import Rig
from teleview.sensors import Frame, Sample, Scan, Source

__all__ = [
    "RerunViewerError",
    "RerunLogger",
    "ViewStats",
    "open_recording",
    "viewer_available",
    "log_source",
    "RerunTee",
    "TIMELINE",
]

TIMELINE = "capture_time"
_EPOCH_THRESHOLD_NS = 1_000_000_000 * 1_000_000_000  # 2001-09-09 in Unix ns


class RerunViewerError(UserError, RuntimeError):
    """No Rerun viewer can be spawned here (no display or no viewer executable)."""


def viewer_available() -> tuple[bool, str]:
    """Whether a native Rerun viewer can be spawned, and why not when it cannot."""
    exe = shutil.which("rerun") or str(Path(sys.executable).with_name("rerun"))
    if not Path(exe).exists():
        return False, "the Rerun viewer executable `rerun` is not on PATH (pip install rerun-sdk provides it)"
    if sys.platform.startswith("linux") and not (
        os.environ.get("DISPLAY") or os.environ.get("WAYLAND_DISPLAY")
    ):
        return False, "there is no display (DISPLAY and WAYLAND_DISPLAY are unset)"
    return True, ""


def open_recording(
    rrd: str | Path | None = None,
    *,
    spawn: bool = False,
    serve: bool = False,
    grpc_port: int | None = None,
    web_port: int | None = None,
    bind_ip: str = "127.0.0.1",
    application_id: str = "teleview",
):
    """A ``rerun.RecordingStream`` writing to the chosen sinks. Returns (stream, serve_url or None).

    ``rrd``: write an .rrd file; ``spawn``: start a native viewer and stream to it (raises
    :class:`RerunViewerError` where none can run); ``serve``: a gRPC server (and a web viewer on ``web_port``)
    that viewers connect to while this process lives, on ``bind_ip`` (``0.0.0.0`` to serve other machines).
    """
    import rerun as rr

    if not (rrd or spawn or serve):
        raise ValueError("choose at least one Rerun sink: an .rrd path, spawn or serve")
    if spawn:
        ok, why = viewer_available()
        if not ok:
            raise RerunViewerError(
                f"cannot spawn the Rerun viewer: {why}; write a file with --rerun out.rrd (open it later with "
                "`rerun out.rrd`) or use --serve and connect a viewer from another machine"
            )
    rec = rr.RecordingStream(application_id, recording_id=f"teleview-{time.time_ns()}")
    sinks = []
    url = None
    if rrd:
        Path(rrd).parent.mkdir(parents=True, exist_ok=True)
        sinks.append(rr.FileSink(str(rrd)))
    if spawn:
        try:
            rr.spawn(connect=False, port=grpc_port or 9876)
        except Exception as exc:  # noqa: BLE001 - rerun raises plain RuntimeErrors here
            raise RerunViewerError(f"cannot spawn the Rerun viewer: {exc}") from exc
        sinks.append(rr.GrpcSink(f"rerun+http://127.0.0.1:{grpc_port or 9876}/proxy"))
    if serve:
        server = rr.GrpcServerSink(bind_ip, grpc_port or 9876)
        sinks.append(server)
        url = server.uri
    rec.set_sinks(*sinks)
    if serve and web_port is not None:
        rr.serve_web_viewer(web_port=web_port, open_browser=False, connect_to=url)
    return rec, url


@dataclass
class ViewStats:
    """Samples logged per sensor, and the capture-time span (ns)."""

    logged: Counter = field(default_factory=Counter)
    first_ns: int | None = None
    last_ns: int | None = None

    @property
    def total(self) -> int:
        return sum(self.logged.values())


class RerunLogger:
    """Logs a rig once and then frames and scans to a ``rerun.RecordingStream``.

    ``color_by``: ``"range"`` (metres from the lidar, 0 to ``max_range_m``) or ``"intensity"``;
    ``jpeg_quality``: images are sent JPEG-compressed (None sends raw RGB).
    """

    def __init__(
        self,
        rec,
        rig: Rig,
        *,
        color_by: str = "range",
        max_range_m: float = 40.0,
        jpeg_quality: int | None = 85,
        point_radius_m: float = 0.03,
    ) -> None:
        if color_by not in ("range", "intensity"):
            raise ValueError(f"color_by must be 'range' or 'intensity', got {color_by!r}")
        self.rec, self.rig = rec, rig
        self.color_by, self.max_range_m = color_by, float(max_range_m)
        self.jpeg_quality, self.point_radius_m = jpeg_quality, float(point_radius_m)
        self.stats = ViewStats()
        self._epoch: bool | None = None
        self._intensity_hi: dict[str, float] = {}
        self.log_rig()

    @staticmethod
    def camera_path(name: str) -> str:
        return f"rig/{name}"

    @staticmethod
    def image_path(name: str) -> str:
        return f"rig/{name}/image"

    @staticmethod
    def lidar_path(name: str) -> str:
        return f"rig/{name}"

    @staticmethod
    def points_path(name: str) -> str:
        return f"rig/{name}/points"

    def log_rig(self) -> None:
        import rerun as rr

        rec = self.rec
        rec.log("rig", rr.ViewCoordinates.FLU, static=True)
        for name, spec in self.rig.cameras.items():
            cam = spec.model
            t = spec.rig_from_camera
            rec.log(
                self.camera_path(name), rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]), static=True
            )
            rec.log(
                self.image_path(name),
                rr.Pinhole(
                    image_from_camera=cam.K,
                    resolution=[cam.width, cam.height],
                    camera_xyz=rr.ViewCoordinates.RDF,
                ),
                static=True,
            )
        for name, spec in self.rig.lidars.items():
            t = spec.rig_from_lidar
            rec.log(
                self.lidar_path(name), rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]), static=True
            )
            rec.log(self.lidar_path(name), rr.ViewCoordinates.FLU, static=True)
        for name, box in self.rig.occluders.items():
            t = box.rig_from_box
            rec.log(
                f"rig/occluders/{name}", rr.Transform3D(translation=t[:3, 3], mat3x3=t[:3, :3]), static=True
            )
            rec.log(
                f"rig/occluders/{name}",
                rr.Boxes3D(half_sizes=[np.asarray(box.size_m) / 2], labels=[name]),
                static=True,
            )

    def _set_time(self, t_ns: int) -> None:
        if self._epoch is None:
            self._epoch = t_ns >= _EPOCH_THRESHOLD_NS
        if self._epoch:
            self.rec.set_time(TIMELINE, timestamp=np.datetime64(int(t_ns), "ns"))
        else:
            self.rec.set_time(TIMELINE, duration=np.timedelta64(int(t_ns), "ns"))

    def log(self, sample: Sample) -> None:
        import rerun as rr

        self._set_time(sample.capture_ns)
        if isinstance(sample, Frame):
            img = rr.Image(sample.image, color_model="RGB")
            if self.jpeg_quality is not None:
                img = img.compress(jpeg_quality=int(self.jpeg_quality))
            self.rec.log(self.image_path(sample.camera), img)
        elif isinstance(sample, Scan):
            from teleview.views.overlay import value_colours  # the depth tiles' colours

            if self.color_by == "range":
                values, near, far = np.linalg.norm(sample.points, axis=1), 0.0, self.max_range_m
            else:
                values = sample.intensity
                hi = max(
                    self._intensity_hi.get(sample.lidar, 0.0),
                    float(np.percentile(values, 99)) if len(values) else 0.0,
                )
                self._intensity_hi[sample.lidar] = hi
                near, far = hi, 0.0  # strong returns red
            self.rec.log(
                self.points_path(sample.lidar),
                rr.Points3D(sample.points, colors=value_colours(values, near, far), radii=self.point_radius_m),
            )
        else:
            raise TypeError(f"can only log Frame or Scan, got {type(sample).__name__}")
        self.stats.logged[sample.sensor] += 1
        t = sample.capture_ns
        self.stats.first_ns = t if self.stats.first_ns is None else min(self.stats.first_ns, t)
        self.stats.last_ns = t if self.stats.last_ns is None else max(self.stats.last_ns, t)


def log_source(
    source: Source,
    rec,
    *,
    max_samples: int | None = None,
    duration_s: float | None = None,
    on_sample: Callable[[Sample, ViewStats], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    read_timeout_s: float = 1.0,
    **logger_options,
) -> ViewStats:
    """Log ``source``'s rig, then its samples until it ends, ``max_samples``, or ``duration_s`` of capture time."""
    logger = RerunLogger(rec, source.rig, **logger_options)
    for sample in source.samples(
        max_samples=max_samples, duration_s=duration_s, should_stop=should_stop, read_timeout_s=read_timeout_s
    ):
        logger.log(sample)
        if on_sample is not None:
            on_sample(sample, logger.stats)
    rec.flush()
    return logger.stats


class RerunTee(Source):
    """Passes a source through, logging every sample to a spawned Rerun viewer on the way. What else the inner
    source offers (the transport's encoded passthrough) is the inner source's."""

    def __init__(self, inner: Source):
        self.inner, self.rig = inner, inner.rig
        rec, _ = open_recording(spawn=True)  # raises RerunViewerError with what to do instead
        self.logger = RerunLogger(rec, inner.rig)

    def __getattr__(self, name: str):
        return getattr(self.__dict__["inner"], name)

    def __setattr__(self, name: str, value) -> None:
        if name == "on_encoded":
            setattr(self.inner, name, value)
        else:
            super().__setattr__(name, value)

    @property
    def finished(self) -> bool:
        return self.inner.finished

    def streams(self):
        return self.inner.streams()

    def read(self, timeout_s=None):
        sample = self.inner.read(timeout_s)
        if sample is not None:
            self.logger.log(sample)
        return sample

    def close(self) -> None:
        self.inner.close()
