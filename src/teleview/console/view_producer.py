"""The console's derived views from teleview.views.ViewPipeline: the augmented view (occluder removed; a rig without
an occluder shows camera A as it is), the two novel views, and camera A's completed depth, with the pipeline's
per-stage timings. Frames that carry their own rig (``Frame.rig``) re-target the pipeline, and ``streams`` then
holds the new sizes."""

from __future__ import annotations

import threading

import cv2
import numpy as np

from teleview.geometry import as_transform, rotation_x, rotation_z
from teleview.rig import Rig
from teleview.sensors import Frame, Scan
from teleview.views.pipeline import PipelineConfig, ViewPipeline

__all__ = ["ViewPipelineProducer", "colourise_depth"]

#: page toggle name -> pipeline stage it switches
TOGGLES = {"occluder_removal": "occluder", "lidar_filter": "filter", "pierce_removal": "pierce"}


def colourise_depth(depth_m: np.ndarray, max_depth_m: float = 30.0) -> np.ndarray:
    """(H, W) metres to RGB, near = red, far = blue (OpenCV's JET on inverse distance); unknown (0) = black."""
    valid = depth_m > 0
    level = np.zeros(depth_m.shape, np.uint8)
    level[valid] = np.clip(255 * (1.0 - depth_m[valid] / max_depth_m), 0, 255).astype(np.uint8)
    rgb = cv2.applyColorMap(level, cv2.COLORMAP_JET)[:, :, ::-1].copy()
    rgb[~valid] = 0
    return rgb


class ViewPipelineProducer:
    """Adapts ViewPipeline to the console: stream names, toggles and draggable novel-view poses."""

    def __init__(self, rig: Rig, config: PipelineConfig | None = None):
        self.pipeline = ViewPipeline(rig, config or PipelineConfig())
        p = self.pipeline
        self._novel_key = {f"novel_{k}": k for k in p.novel_cameras}
        self.novel_views = {
            name: {"yaw_deg": 0.0, "pitch_deg": 0.0, "x_m": 0.0, "y_m": 0.0, "z_m": 0.0}
            for name in self._novel_key
        }
        self._lock = threading.Lock()
        self._follow_rig()
        self.augmentations = {name: p.enabled[stage] for name, stage in TOGGLES.items()}
        self.last_counts: dict[str, int] = {}
        self.last_flags: list[str] = []

    def _follow_rig(self) -> None:
        """Stream sizes and the novel views' home poses from the pipeline's (current) rig; the page's offsets
        of each novel view are applied again from the new home."""
        p = self.pipeline
        self.rig = p.rig
        cam_a = p.rig.camera(p.camera_a)
        self.home = {f"novel_{k}": v.world_from_camera.copy() for k, v in p.novel_cameras.items()}
        dcam = p._depth_cams[p.camera_a]
        streams = {"augmented": (cam_a.width, cam_a.height)}
        for name, key in self._novel_key.items():
            c = p.novel_cameras[key]
            streams[name] = (c.width, c.height)
        streams["depth"] = (dcam.width, dcam.height)
        self.streams = streams
        for view, offsets in self.novel_views.items():
            if any(offsets.values()):
                p.set_novel_pose(self._novel_key[view], self._pose(view, offsets))

    def set_augmentation(self, name: str, enabled: bool) -> None:
        with self._lock:
            self.augmentations[name] = enabled
            self.pipeline.enabled[TOGGLES[name]] = enabled

    def set_novel_pose(self, view: str, offsets: dict) -> None:
        """Offsets from the view's home pose: yaw about rig z and pitch about the camera's x at the camera centre,
        then a translation in the rig frame (x forward, y left, z up), metres."""
        with self._lock:
            pose = self._pose(view, offsets)
            self.novel_views[view] = dict(offsets)
            self.pipeline.set_novel_pose(self._novel_key[view], pose)

    def _pose(self, view: str, offsets: dict) -> np.ndarray:
        home = self.home[view]
        rot = (
            rotation_z(np.radians(offsets["yaw_deg"]))
            @ home[:3, :3]
            @ rotation_x(np.radians(offsets["pitch_deg"]))
        )
        return as_transform(rot, home[:3, 3] + [offsets["x_m"], offsets["y_m"], offsets["z_m"]])

    def process(
        self, frames: dict[str, Frame], scan: Scan | None
    ) -> tuple[dict[str, np.ndarray], dict[str, float]]:
        with self._lock:
            rig = self.pipeline.rig_of(frames)
            if rig is not self.rig:  # frames with their own rig (KITTI object frames): sizes and poses follow
                self.pipeline.set_rig(rig)
                self._follow_rig()
            res = self.pipeline.process(frames, scan)
        self.last_counts, self.last_flags = res.counts, res.flags
        out: dict[str, np.ndarray] = {}
        if res.augmented is not None:
            out["augmented"] = res.augmented
        for name, key in self._novel_key.items():
            if key in res.novel:
                out[name] = res.novel[key]
        depth = res.depths.get(self.pipeline.camera_a)
        if depth is not None:
            out["depth"] = colourise_depth(depth)
        return out, {f"{k}_ms": v for k, v in res.stage_ms.items()}
