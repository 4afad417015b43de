"""The console's derived views from teleview.views.ViewPipeline: the augmented view (occluder removed; a rig without
an occluder shows camera A as it is), the two novel views, and camera A's completed depth, with the pipeline's
per-stage timings. Frames that carry their own rig (``Frame.rig``) re-target the pipeline, and ``streams`` then
holds the new sizes.

With ``scan_thread`` (the live console) the work of each new scan (projection, pierce-through removal, ground,
completion, the occluder refill's and the novel views' geometry) runs on its own thread, in a second pipeline, while
the frames go on through the first with the geometry of the last scan that is ready: a frame never waits for a
scan, and the views follow the cameras. A scan that arrives while the last one is still being worked on waits;
a newer one replaces it."""

from __future__ import annotations

import threading
from dataclasses import replace

import numpy as np

from teleview.console.engine import shrink
from teleview.geometry import as_transform, rotation_x, rotation_z
from teleview.motion import EgoMotion
from teleview.rig import Rig
from teleview.sensors import Frame, Scan
from teleview.views.overlay import colourise_depth
from teleview.views.pipeline import PipelineConfig, ViewPipeline
from teleview.workers import LatestWorker

__all__ = ["ViewPipelineProducer", "colourise_depth"]

#: how much lower the scan thread runs than the frames (nice increment)
SCAN_NICE = 10

#: page toggle name -> pipeline stage it switches
TOGGLES = {"occluder_removal": "occluder", "lidar_filter": "filter", "pierce_removal": "pierce"}


class ViewPipelineProducer:
    """Adapts ViewPipeline to the console: stream names, toggles and draggable novel-view poses."""

    def __init__(
        self, rig: Rig, config: PipelineConfig | None = None, scan_thread: bool = False, poses=None
    ):
        """``poses``: the source's pose stream on a moving machine (a source with ``pose_stream`` and
        ``poses_between``, as the driving sim): the pipeline that works on the scans then moves each scan's points
        to each frame's time (:class:`~teleview.motion.EgoMotion`), and :attr:`motion` says how that goes."""
        self._poses = poses if poses is not None and getattr(poses, "pose_stream", None) else None
        self._ego = None if self._poses is None else EgoMotion(use_odometry=False, name=self._poses.pose_stream)
        self._fed_ns: int | None = None
        #: the ego-motion's source and state for the page (None: a standing rig, no pose stream)
        self.motion: dict | None = None
        self._config = config or PipelineConfig()
        self._last_scan: Scan | None = None
        self.source_rig = rig
        self._scan_thread = scan_thread
        #: the views are made from the cameras' frames at this fraction of their size (see set_view_scale)
        self.view_scale = 1.0
        self._want_scale = 1.0
        self._lock = threading.Lock()
        self.novel_views: dict[str, dict] = {}
        self.augmentations: dict[str, bool] = {}
        self.last_counts: dict[str, int] = {}
        self.last_flags: list[str] = []
        self._bg: ViewPipeline | None = None
        if scan_thread:
            self._ready_lock = threading.Lock()
            self._ready: dict | None = None  # the scan thread's finished state, for the frame path to adopt
            self._scan_ms: dict[str, float] = {}
            self._bg_lock = threading.Lock()  # the scan thread's pipeline: its work, or a page's change to it
        self._build(rig, self._config, warm_up=True)
        p = self.pipeline
        self.novel_views = {
            name: {"yaw_deg": 0.0, "pitch_deg": 0.0, "x_m": 0.0, "y_m": 0.0, "z_m": 0.0}
            for name in self._novel_key
        }
        self.augmentations = {name: p.enabled[stage] for name, stage in TOGGLES.items()}
        if scan_thread:  # a newer scan replaces one still waiting for the scan thread
            self._worker = LatestWorker(self._scan_work, "teleview-scan", nice=SCAN_NICE)

    def _build(self, rig: Rig, config: PipelineConfig, warm_up: bool = False) -> None:
        """The frame path's pipeline (and the scan thread's) for ``rig``; the page's toggles and novel-view
        offsets carried over."""
        self.pipeline = ViewPipeline(rig, config, warm_up=warm_up, ego=None if self._scan_thread else self._ego)
        self._novel_key = {f"novel_{k}": k for k in self.pipeline.novel_cameras}
        if self._scan_thread:
            with self._bg_lock:
                self._bg = ViewPipeline(rig, config, warm_up=False, ego=self._ego)
            with self._ready_lock:
                self._ready = None  # made on another rig
        for name, on in self.augmentations.items():
            for p in (self.pipeline, self._bg):
                if p is not None:
                    p.enabled[TOGGLES[name]] = on
        self._follow_rig()

    def set_view_scale(self, scale: float) -> None:
        """Make the views from the cameras' frames at ``scale`` (0 < scale <= 1) of their size from the next frame
        on: the console asks for 0.5 while every page shows the augmented view at half camera A's width or less.
        The depth and the novel views keep their resolution (their scales are divided by ``scale``), the
        augmented view is made at the scaled size, so its per-frame work falls by the square. Frames that carry
        their own rig are always taken at their own size. The pipelines start again (a new rig)."""
        if not 0 < scale <= 1:
            raise ValueError(f"view scale must be in (0, 1], got {scale}")
        self._want_scale = float(scale)

    def _rescale(self, scale: float) -> None:
        cfg = self._config
        rig = self.source_rig
        if scale != 1.0:
            cameras = {n: replace(c, model=c.model.scaled(scale)) for n, c in rig.cameras.items()}
            rig = Rig(rig.name, cameras, rig.lidars, rig.occluders)
            cfg = replace(
                cfg, depth_scale=min(1.0, cfg.depth_scale / scale), novel_scale=min(1.0, cfg.novel_scale / scale)
            )
        self._build(rig, cfg)
        self.view_scale = scale

    def _scaled_frames(self, frames: dict[str, Frame]) -> dict[str, Frame]:
        """Each frame shrunk to its camera's size in the pipeline's (scaled) rig."""
        rig = self.pipeline.rig
        out = {}
        for name, f in frames.items():
            if f is None or name not in rig.cameras:
                out[name] = f
                continue
            cam = rig.camera(name)
            if f.image.shape[:2] == (cam.height, cam.width):
                out[name] = f
                continue
            out[name] = Frame(shrink(f.image, cam.width, cam.height), f.camera, f.capture_ns, f.seq)
        return out

    def _follow_rig(self) -> None:
        """Stream sizes and the novel views' home poses from the pipeline's (current) rig; the page's offsets
        of each novel view are applied again from the new home."""
        p = self.pipeline
        self.rig = p.rig
        cam_a = p.rig.camera(p.camera_a)
        self.home = {f"novel_{k}": v.world_from_camera.copy() for k, v in p.novel_cameras.items()}
        dcam = p.depth_camera(p.camera_a)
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
            for p in self._pipelines():
                p.enabled[TOGGLES[name]] = enabled

    def _pipelines(self):
        """The frame path's pipeline, and the scan thread's (while it is not working on a scan)."""
        yield self.pipeline
        if self._bg is not None:
            with self._bg_lock:
                yield self._bg

    def set_novel_pose(self, view: str, offsets: dict) -> None:
        """Offsets from the view's home pose: yaw about rig z and pitch about the camera's x at the camera centre,
        then a translation in the rig frame (x forward, y left, z up), metres."""
        with self._lock:
            pose = self._pose(view, offsets)
            self.novel_views[view] = dict(offsets)
            for p in self._pipelines():
                p.set_novel_pose(self._novel_key[view], pose)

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
            own_rig = any(isinstance(f, Frame) and f.rig is not None for f in frames.values())
            want = 1.0 if own_rig else self._want_scale
            if scan is not None:
                self._last_scan = scan
            if want != self.view_scale:
                self._rescale(want)
                scan = scan or self._last_scan  # the new pipelines start from the newest scan, not from none
            if self.view_scale != 1.0:
                frames = self._scaled_frames(frames)
            rig = self.pipeline.rig_of(frames)
            if rig is not self.rig:  # frames with their own rig (KITTI object frames): sizes and poses follow
                self.pipeline.set_rig(rig)
                self._follow_rig()
            scan_ms: dict[str, float] = {}
            if self._bg is not None and rig is self._bg.rig:
                if scan is not None:
                    self._submit(frames, scan)
                    scan = None
                scan_ms = self._adopt()
            if scan is not None:
                self._feed_poses(frames, scan)
            res = self.pipeline.process(frames, scan)
            if scan is not None:
                self._note_motion(res)
            if scan_ms:  # the per-scan stages ran on the scan thread: report their times
                res.stage_ms.update(scan_ms)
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

    # -- the moving machine -----------------------------------------------------------------------------------
    def _feed_poses(self, frames: dict[str, Frame], scan: Scan) -> None:
        """Give the ego-motion the pose stream's samples up to the newest of the scan's points and the frames (on
        the thread that works on the scan, the only one that uses the ego-motion)."""
        if self._ego is None:
            return
        times = [f.capture_ns for f in frames.values() if f is not None]
        if scan.time_ns.size:
            times += [int(scan.time_ns.min()), int(scan.time_ns.max())]
        t1 = max([scan.capture_ns, *times])
        t0 = self._fed_ns if self._fed_ns is not None else min([scan.capture_ns, *times]) - 10**8
        traj = self._poses.poses_between(t0, t1)
        if traj is not None:
            for t, pose in zip(traj.times_ns, traj.world_from_rig, strict=True):
                self._ego.add_pose(int(t), pose)
            self._fed_ns = t1

    def _note_motion(self, res) -> None:
        """The ego-motion's state after a scan, for the page: moving (each scan's points moved to each frame's
        time), standing (the temporal filter runs), or no motion known yet."""
        if self._ego is None:
            return
        if any(f.kind == "ego_motion_unknown" for f in res.flags):
            state = "no motion known yet"
        elif res.counts.get("filter_bypassed_moving"):
            state = "moving: points moved to each frame's time"
        else:
            state = "standing"
        self.motion = {"source": self._ego.source, "state": state}

    # -- the scan thread ----------------------------------------------------------------------------------------
    def _submit(self, frames: dict[str, Frame], scan: Scan) -> None:
        self._worker.submit((dict(frames), scan))

    def _scan_work(self, item: tuple) -> None:
        frames, scan = item
        with self._bg_lock:
            self._feed_poses(frames, scan)
            res = self._bg.process(frames, scan)  # the scan's work and, for its frames, the views' geometry
            state = self._bg.handoff()
            rig = self._bg.rig
        self._note_motion(res)
        stages = ("filter", "project", "pierce", "ground", "complete")
        ms = {k: v for k, v in res.stage_ms.items() if k in stages}
        with self._ready_lock:
            self._ready = {"state": state, "ms": ms, "rig": rig}

    def _adopt(self) -> dict[str, float]:
        """Take over the scan thread's finished state (its scan, depths and geometry caches), if any; the per-scan
        stage times of the last scan worked on."""
        with self._ready_lock:
            ready, self._ready = self._ready, None
        if ready is not None and ready["rig"] is self.pipeline.rig:  # (not work on a rig since replaced)
            self.pipeline.adopt(ready["state"])
            self._scan_ms = ready["ms"]
        return dict(self._scan_ms)

    def wait_scans(self, timeout_s: float = 30.0) -> bool:
        """Block until the scan thread has worked on every scan given so far (for tests and lossless runs)."""
        if self._bg is None:
            return True
        return self._worker.wait_idle(timeout_s)

    def close(self) -> None:
        if self._bg is not None:
            self._worker.close()
