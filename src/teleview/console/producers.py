"""What the console shows beyond the raw cameras: views computed from the latest frames and scan.

A producer has ``streams`` (name -> (width, height)), ``augmentations`` (toggle name -> enabled), ``novel_views``
(names whose pose the page may drag), and ``process(frames, scan) -> (images by stream name, stage timings ms)``;
each scan is given once, ``scan`` None meaning the last one again (its per-scan work is already done).
"""

from __future__ import annotations

import time

import numpy as np

from teleview.rig import Rig
from teleview.sensors import Frame, Scan
from teleview.views.overlay import draw_points, scan_pixels

__all__ = ["LidarOverlayProducer", "make_producer"]


class LidarOverlayProducer:
    """The lidar view: the primary camera's image with the latest scan's points drawn in by depth (for a rig
    without a lidar it has no streams, so the console shows the cameras only)."""

    def __init__(self, rig: Rig, camera: str | None = None, lidar: str | None = None):
        self.rig = rig
        self.camera = camera or next(iter(rig.cameras))
        self.lidar = lidar or next(iter(rig.lidars), None)
        cam = rig.camera(self.camera)
        # a rig without a lidar has no lidar view: the console then shows its cameras only
        self.streams = {"lidar_view": (cam.width, cam.height)} if self.lidar else {}
        self.augmentations = {"lidar_points": True} if self.lidar else {}
        self.novel_views: dict[str, dict] = {}
        self._scan: Scan | None = None

    def set_augmentation(self, name: str, enabled: bool) -> None:
        self.augmentations[name] = enabled

    def set_novel_pose(self, view: str, offsets: dict) -> None:
        raise KeyError(view)

    def process(
        self, frames: dict[str, Frame], scan: Scan | None
    ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        frame = frames.get(self.camera)
        if frame is None:
            return {}, {}
        t0 = time.perf_counter()
        image = frame.image
        rig = frame.rig or self.rig  # a frame with its own calibration (KITTI object frames) is drawn with it
        if scan is not None:
            self._scan = scan
        scan = self._scan  # each scan is given once (None: the last one again)
        if scan is not None and self.augmentations["lidar_points"]:
            uv, depth = scan_pixels(scan.points, rig.camera(self.camera), rig.lidars[self.lidar].rig_from_lidar)
            image = draw_points(image, uv, depth, radius_px=2)
        return {"lidar_view": image}, {"lidar_overlay_ms": (time.perf_counter() - t0) * 1e3}


def make_producer(rig: Rig, scan_thread: bool = False, poses=None):
    """The richest producer this rig supports: the full view pipeline (augmented view, novel views, depth) when it
    has a camera and a lidar, one camera being enough (without an occluder the augmented view is the camera as it
    is); without a lidar, no derived views. ``scan_thread``: each scan's work on its own thread, so frames never
    wait for it (live); without it every view is made from the newest scan (offline, reproducible). ``poses``: the
    source, when it has a pose stream (a moving machine: :class:`ViewPipelineProducer`)."""
    if rig.lidars and rig.cameras:
        from teleview.console.view_producer import ViewPipelineProducer

        return ViewPipelineProducer(rig, scan_thread=scan_thread, poses=poses)
    return LidarOverlayProducer(rig)
