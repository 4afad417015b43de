"""ViewPipeline: per frame, on the latest data only, one augmented view and the novel views, with stage timing.

    pipe = ViewPipeline(rig, PipelineConfig())          # warms numba up (compiled kernels load from the cache)
    result = pipe.process({"cam_a": frame_a, "cam_b": frame_b}, scan)   # scan may be None: the last one is used
    result.augmented, result.novel["behind"], result.depths["cam_a"], result.stage_ms, result.counts, result.flags
    pipe.set_novel_pose("behind", rig_from_camera)        # move a virtual camera
    pipe.enabled["occluder"] = False                      # toggle an augmentation or stage

Stages: ``filter`` (per-ray temporal filter, once per new scan), ``project`` (z-buffered projection into each
camera at ``depth_scale`` of its resolution), ``pierce`` (pierce-through removal), ``ground`` (ground plane fitted to
the scan, seeding depth where the lidar cannot see the ground), ``complete`` (depth completion),
``occluder`` (camera A's occluder refilled from camera B), ``novel`` (virtual cameras). The depth of the augmented
camera is the depth of what lies behind the occluder (the occluder's own points left out); the occluder pixels
of the other cameras are not splatted into novel views, so the novel views are diminished as well.

A source whose calibration changes from frame to frame (KITTI object frames) hands each frame its rig
(``Frame.rig``): when camera A's frame carries a rig other than the pipeline's, :meth:`ViewPipeline.process` re-targets
to it first (:meth:`ViewPipeline.set_rig`: sizes, projections and novel cameras follow the new rig, the lidar history
starts again) and says so in ``counts["rig_changed"]``; a frame of another camera still carrying the old rig is left
out (flag ``other_rig_frame``). A rig of one camera runs every stage: its augmented view is its frame (as it is
when the rig has no occluder), its depth is completed and its novel views are splatted from that one camera.

On a moving machine give the pipeline an ego-motion (``ViewPipeline(rig, config, ego=EgoMotion(...))``: the
source's pose stream, or lidar odometry): each scan's points are then moved, per point from its own capture time,
to the capture time of each camera's frame the scan is projected for (points on an occluder, which moves with the
machine, stay as measured), and the per-ray temporal filter, which assumes a standing rig, lets a scan taken while
the machine moves pass as it is (``counts["filter_bypassed_moving"]``).

Bad input never raises in :meth:`ViewPipeline.process`: a missing frame, an empty or non-finite scan, a camera
the lidar does not see or a stage that fails is reported in ``flags`` and ``counts`` and the rest goes on.
"""

from __future__ import annotations

import time
from collections.abc import Mapping
from dataclasses import dataclass, field, replace

import numpy as np

from teleview.depth import (
    CompletionConfig,
    GroundPlane,
    PierceConfig,
    TemporalFilter,
    TemporalFilterConfig,
    complete,
    fit_ground_plane,
    project_scan,
    remove_behind_boxes,
    remove_pierce_through,
    seed_ground,
    window_for,
)
from teleview.depth.gpu import available as gpu_available
from teleview.depth.gpu import complete as gpu_complete
from teleview.depth.occluders import OccluderConfig, lidar_points_in_rig, occluder_mask, points_in_occluders
from teleview.geometry import CameraModel, invert, look_at, transform_points
from teleview.motion import EgoMotion, points_at_time
from teleview.rig import Rig
from teleview.sensors import Frame, Scan

from ._grids import normalised_grid, resize_to
from .gpu import render as gpu_render
from .novel import RenderConfig, render
from .occluder import remove_occluder

__all__ = [
    "Flag",
    "PipelineConfig",
    "ViewPipeline",
    "ViewResult",
    "STAGES",
    "default_novel_cameras",
    "tune_allocator",
]

STAGES = ("filter", "project", "pierce", "ground", "complete", "occluder", "novel")


@dataclass(frozen=True)
class PipelineConfig:
    """What the pipeline does and at which resolution.

    ``augmented_camera``/``helper_camera``: camera A (its occluder removed) and camera B (refills it); ``None``
    picks the rig's first and second camera. ``depth_scale``: depth images are computed at this fraction of each
    camera's resolution. ``novel_scale``: novel views at this fraction of camera A's resolution.
    ``max_scan_age_ms``: a scan older than this (against the newest frame) is still used but flagged stale.
    ``threads``: the cameras' completions and the novel views each run in this many threads (1 = one after
    another, each completion then splitting its large levels over ``completion_config.threads``). The output does
    not depend on it.
    ``depth_per_frame``: False (default): each camera's depth is completed once per scan, guided by the camera's
    frame that the scan arrived with, and kept until the next scan (the sparse depth changes only with the scan,
    and the guide image closest to the scan's time is the one whose edges agree with its points); True: completed
    again for every frame, guided by that frame.
    ``backend``: ``"cpu"`` (numba/OpenCV), ``"gpu"`` (completion and novel views through CuPy,
    :mod:`teleview.depth.gpu` and :mod:`teleview.views.gpu`; refused when CuPy or a CUDA device is missing) or
    ``"auto"`` (the GPU when one is present, else the CPU).
    """

    augmented_camera: str | None = None
    helper_camera: str | None = None
    lidar: str | None = None
    depth_scale: float = 0.5
    novel_scale: float = 0.5
    completion: str = "guided"
    filter: TemporalFilterConfig = field(default_factory=TemporalFilterConfig)
    pierce: PierceConfig | None = None
    completion_config: CompletionConfig = field(default_factory=CompletionConfig)
    occluder: OccluderConfig | None = None
    render: RenderConfig = field(default_factory=RenderConfig)
    max_scan_age_ms: float = 250.0
    threads: int = 2
    depth_per_frame: bool = False
    backend: str = "auto"


class Flag(str):
    """One thing that went wrong or was missing in a frame: its text (``"stale_scan: 310 ms old"``) with its
    ``kind``, the fixed word before the colon (``"stale_scan"``), for counting and tests."""

    __slots__ = ()

    @property
    def kind(self) -> str:
        return self.split(":", 1)[0]


@dataclass(frozen=True, eq=False)
class ViewResult:
    """One frame's output.

    ``augmented`` (H, W, 3) uint8 camera A with the occluder removed (camera A's frame as is when that stage is
    off; ``None`` without a frame of A); ``novel`` name -> (h, w, 3) uint8; ``depths`` camera -> dense (h, w)
    float32 metres at ``depth_scale``; ``occluder_mask`` camera A's occluder pixels; ``stage_ms`` per stage and
    ``total``; ``counts`` (points, filled drop-outs, pierce-through removed, refilled pixels, ...); ``flags``
    what went wrong or was missing (:class:`Flag`; empty when all is well); ``scan_seq`` the scan used.
    """

    augmented: np.ndarray | None
    novel: dict[str, np.ndarray]
    depths: dict[str, np.ndarray]
    occluder_mask: np.ndarray | None
    stage_ms: dict[str, float]
    counts: dict[str, int]
    flags: list[str]
    scan_seq: int | None
    frame_ns: int | None


def default_novel_cameras(rig: Rig, camera_a: str, scale: float = 0.5) -> dict[str, CameraModel]:
    """The two default virtual cameras, with camera A's intrinsics scaled by ``scale``.

    ``behind``: 4 m behind and 1.5 m above the cameras' mean centre, looking at a point 10 m ahead on the
    machine's axis at camera height; ``between``: at the cameras' mean centre with camera A's orientation.
    """
    base = rig.camera(camera_a).scaled(scale)
    centres = np.array([spec.model.centre_in_world for spec in rig.cameras.values()])
    mid = centres.mean(axis=0)
    fwd = rig.camera(camera_a).world_from_camera[:3, 2].copy()
    fwd[2] = 0.0
    n = np.linalg.norm(fwd)
    fwd = np.array([1.0, 0.0, 0.0]) if n < 1e-6 else fwd / n
    eye = mid - 4.0 * fwd + np.array([0.0, 0.0, 1.5])
    target = mid + 10.0 * fwd
    between = rig.camera(camera_a).world_from_camera.copy()
    between[:3, 3] = mid
    return {
        "behind": base.with_pose(look_at(eye, target)),
        "between": base.with_pose(between),
    }


def tune_allocator() -> bool:
    """Keep freed memory in the process (glibc ``mallopt``): per-frame image buffers then stop paying page faults.

    Process-wide, so it is the application's choice (the demo and the benchmark call it); returns False where
    glibc is not there.
    """
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    ok = libc.mallopt(m_mmap_threshold, 512 * 1024 * 1024) == 1
    return libc.mallopt(m_trim_threshold, 1024 * 1024 * 1024) == 1 and ok


def _resolve_backend(backend: str) -> str:
    """ "cpu" or "gpu" for a PipelineConfig.backend value."""
    if backend not in ("auto", "cpu", "gpu"):
        raise ValueError(f"PipelineConfig.backend must be 'auto', 'cpu' or 'gpu', got {backend!r}")
    if backend == "cpu":
        return "cpu"
    present = gpu_available()
    if backend == "gpu" and not present:
        raise ValueError(
            "PipelineConfig.backend='gpu' needs CuPy and a CUDA device (pip install -e '.[gpu]'); "
            "none was found: use backend='auto' or 'cpu'"
        )
    return "gpu" if present else "cpu"


def _capture(fn, *args):
    """(True, fn(*args)) or (False, the exception it raised)."""
    try:
        return True, fn(*args)
    except Exception as exc:  # reported by the caller as a stage failure
        return False, exc


def _ms(t0: float) -> float:
    return (time.perf_counter() - t0) * 1e3


class ViewPipeline:
    """All view-generation stages for one rig. Not thread-safe: one caller feeds it frames in time order."""

    #: a machine slower than this (m/s, and deg/s of turn) counts as standing: the temporal filter runs
    STANDING_M_S, STANDING_DEG_S = 0.05, 0.5

    def __init__(
        self,
        rig: Rig,
        config: PipelineConfig = PipelineConfig(),
        warm_up: bool = True,
        ego: EgoMotion | None = None,
    ) -> None:
        self.config = config
        #: the rig's motion (None: a standing rig); see the module's docstring
        self.ego = ego
        self.backend = _resolve_backend(config.backend)
        self.enabled: dict[str, bool] = {s: True for s in STAGES}
        self.rig_changes = 0
        self._bind(rig)
        self._pool = None
        self.frames_processed = 0
        self.errors: dict[str, int] = {}
        if warm_up:
            self.warm_up()

    def _bind(self, rig: Rig) -> None:
        """Everything that depends on the rig; the lidar history and every per-scan cache start empty."""
        config = self.config
        if not rig.cameras:
            raise ValueError(f"ViewPipeline: rig {rig.name!r} has no camera")
        if not rig.lidars:
            raise ValueError(f"ViewPipeline: rig {rig.name!r} has no lidar")
        names = list(rig.cameras)
        camera_a = config.augmented_camera or names[0]
        camera_b = config.helper_camera or (names[1] if len(names) > 1 else None)
        for n in (camera_a, camera_b):
            if n is not None:
                rig.camera(n)  # raises KeyError naming the rig's cameras
        lidar = rig.lidar(config.lidar or next(iter(rig.lidars)))
        # nothing above changed the pipeline: a rig it cannot use leaves it as it was
        self.rig, self.camera_a, self.camera_b, self.lidar = rig, camera_a, camera_b, lidar
        self.filter = TemporalFilter.for_lidar(self.lidar, config.filter)
        self.novel_cameras: dict[str, CameraModel] = default_novel_cameras(
            rig, self.camera_a, config.novel_scale
        )
        s = config.depth_scale
        self._depth_cams = {
            n: spec.model.scaled(s) if s != 1 else spec.model for n, spec in rig.cameras.items()
        }
        self._camera_from_lidar = {
            n: cam.camera_from_world @ self.lidar.rig_from_lidar for n, cam in self._depth_cams.items()
        }
        self._pierce = {
            n: config.pierce
            or window_for(cam, self.lidar.columns, self.lidar.beams, self.lidar.vertical_fov_deg)
            for n, cam in self._depth_cams.items()
        }
        if config.occluder is not None:
            self._occ_cfg = config.occluder
        else:
            p = window_for(
                rig.camera(self.camera_a), self.lidar.columns, self.lidar.beams, self.lidar.vertical_fov_deg
            )
            self._occ_cfg = OccluderConfig(close_px=(p.half_width_px, p.half_height_px))
        for n, spec in rig.cameras.items():  # ray grids used per frame, computed once
            normalised_grid(spec.model, spec.model.height, spec.model.width)
            normalised_grid(spec.model, self._depth_cams[n].height, self._depth_cams[n].width)
        self._scan: Scan | None = None
        self._scan_counts: dict[str, int] = {}
        #: the ego-motion's trajectory for the current scan's work (None: the rig is taken as standing)
        self._traj = None
        self._plane: GroundPlane | None = None
        self._work: dict | None = None
        self._work_key: tuple | None = None
        #: camera -> (the scan work's key it was completed for, dense depth)
        self._dense: dict[str, tuple[tuple, np.ndarray]] = {}
        #: novel view -> its splat cache (views.novel.splat_camera)
        self._splats: dict[str, dict] = {}
        #: the occluder refill's geometry (views.occluder.remove_occluder)
        self._refill: dict = {}
        #: camera -> its frame at depth resolution, made this frame by the scan work's completion
        self._fresh_smalls: dict[str, np.ndarray] = {}

    def set_rig(self, rig: Rig) -> None:
        """Re-target the pipeline to ``rig``: a source whose calibration or image size changes from frame to frame
        (``Frame.rig``; :meth:`process` does this itself when camera A's frame carries another rig).

        Every rig-dependent part is rebuilt, the lidar history and the per-scan caches are forgotten (the new
        calibration is a new start), and the novel views go back to their default poses for the new rig (their
        intrinsics and size follow camera A's). Config and toggles are kept. Raises (KeyError, ValueError) for a
        rig without the configured cameras or a lidar, leaving the pipeline as it was.
        """
        if rig is self.rig:
            return
        self._bind(rig)
        self.rig_changes += 1

    def rig_of(self, frames: Mapping[str, Frame | None] | None) -> Rig:
        """The rig ``frames`` were captured with: camera A's frame's ``Frame.rig`` (else the first frame's that
        carries one), or the pipeline's rig when none does."""
        if not frames:
            return self.rig
        first = frames.get(self.camera_a)
        ordered = [first, *(f for n, f in frames.items() if n != self.camera_a)]
        for fr in ordered:
            if isinstance(fr, Frame) and fr.rig is not None:
                return fr.rig
        return self.rig

    def depth_camera(self, name: str) -> CameraModel:
        """Camera ``name`` at the depth resolution (``depth_scale`` of its own): the size and intrinsics of its
        entry in :attr:`ViewResult.depths`."""
        return self._depth_cams[name]

    # -- control ----------------------------------------------------------------------------------------------
    def set_novel_pose(
        self, name: str, rig_from_camera: np.ndarray, camera: CameraModel | None = None
    ) -> None:
        """Move (or add, with ``camera`` giving intrinsics and size) the virtual camera ``name``."""
        base = camera or self.novel_cameras.get(name)
        if base is None:
            raise KeyError(
                f"no novel view {name!r}; there are {sorted(self.novel_cameras)} (pass camera= to add one)"
            )
        self.novel_cameras[name] = base.with_pose(np.asarray(rig_from_camera, dtype=np.float64))

    #: what one scan's work leaves for the frames: handed from a pipeline that works on scans to one that makes
    #: the views (:meth:`handoff`, :meth:`adopt`)
    _SCAN_STATE = ("_scan", "_scan_counts", "_plane", "_work", "_work_key", "_dense", "_splats", "_refill")

    def handoff(self) -> dict:
        """This pipeline's state of its last scan (the scan, its work, completed depths and the views' kept
        geometry), for another pipeline of the same rig to :meth:`adopt`; this one starts new caches, so it never
        changes what it handed over."""
        state = {k: getattr(self, k) for k in self._SCAN_STATE}
        self._dense, self._splats, self._refill = {}, {}, {}
        return state

    def adopt(self, state: dict) -> None:
        """Make the views from another pipeline's last scan (see :meth:`handoff`): the next :meth:`process` without
        a scan uses its depths and geometry as its own."""
        for k in self._SCAN_STATE:
            setattr(self, k, state[k])

    def reset(self) -> None:
        """Forget the lidar history (after a seek or a gap in the stream)."""
        self.filter.reset()
        self._scan = None
        self._scan_counts = {}
        self._traj = None
        self._work = None
        self._work_key = None
        self._dense = {}
        self._splats, self._refill = {}, {}

    def warm_up(self) -> None:
        """Run every stage once on synthetic data of the real sizes, so no frame of the stream waits for numba."""
        state = (self.filter, self._scan, self.frames_processed)
        self.filter = TemporalFilter.for_lidar(self.lidar, self.config.filter)
        b, c = self.filter.beams, self.filter.columns
        bb, cc = np.mgrid[0:b, 0:c]
        az = np.pi - 2 * np.pi * (cc + 0.5) / c
        lo, hi = self.lidar.vertical_fov_deg or (-16.0, 16.0)
        el = np.radians(np.linspace(hi, lo, b))[:, None] * np.ones((1, c))
        dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
        pts = dirs * 8.0
        # some points on each occluder box, so the occluder path is compiled too
        lidar_from_rig = invert(self.lidar.rig_from_lidar)
        for i, box in enumerate(self.rig.occluders.values()):
            g = np.linspace(-0.4, 0.4, 8)
            local = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3) * np.asarray(box.size_m)
            on_box = transform_points(lidar_from_rig @ box.rig_from_box, local)
            pts[i * on_box.shape[0] : (i + 1) * on_box.shape[0]] = on_box
        pts = pts.astype(np.float32)
        frames = {
            n: Frame(np.full((cam.height, cam.width, 3), 100, np.uint8), n, 0, 0)
            for n, cam in ((n, s.model) for n, s in self.rig.cameras.items())
        }
        for k in range(2):
            scan = Scan(pts, self.lidar.name, k, k, beam=bb.ravel(), column=cc.ravel())
            self.process(frames, scan)
        self.process(frames, None)  # a frame between scans: the kept depth and splats
        self.filter, self._scan, self.frames_processed = state
        self._work, self._work_key, self._dense, self._splats, self._refill = None, None, {}, {}, {}

    # -- the loop ---------------------------------------------------------------------------------------------
    def _stage(self, name, flags, fn, *args, **kwargs):
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # the live loop never dies of one bad input: count it, flag it, go on
            self.errors[name] = self.errors.get(name, 0) + 1
            flags.append(f"{name}_failed: {type(exc).__name__}: {exc}")
            return None

    def _get_pool(self):
        if self._pool is None:
            from concurrent.futures import ThreadPoolExecutor

            self._pool = ThreadPoolExecutor(self.config.threads, thread_name_prefix="teleview-views")
        return self._pool

    def _stage_many(self, name, flags, jobs: dict) -> dict:
        """Run ``jobs`` (key -> (fn, args)) as one stage, in parallel threads when there are several; like
        :meth:`_stage`, a job that raises is counted and flagged and left out of the result."""
        if len(jobs) > 1 and self.config.threads > 1:
            pool = self._get_pool()
            futures = {k: pool.submit(_capture, fn, *args) for k, (fn, args) in jobs.items()}
            done = {k: f.result() for k, f in futures.items()}
        else:
            done = {k: _capture(fn, *args) for k, (fn, args) in jobs.items()}
        out = {}
        for k, (ok, value) in done.items():
            if ok:
                if value is not None:
                    out[k] = value
            else:
                self.errors[name] = self.errors.get(name, 0) + 1
                flags.append(f"{name}_failed: {type(value).__name__}: {value}")
        return out

    def _complete_one(
        self, name: str, img: np.ndarray, sparse: np.ndarray, ignore: np.ndarray | None, threaded: bool
    ):
        """(frame at depth resolution, dense depth) of one camera; ``threaded``: the cameras already run in
        parallel, so the completion itself stays in one thread."""
        cfg = self.config
        small = self._small(name, img)
        ccfg = cfg.completion_config
        if threaded and ccfg.threads != 1:
            ccfg = replace(ccfg, threads=1)
        dense = (gpu_complete if self.backend == "gpu" else complete)(
            sparse,
            small,
            method=cfg.completion,
            config=ccfg,
            ignore_colour=ignore if cfg.completion == "guided" else None,
        )
        return small, dense

    def _small(self, name: str, img: np.ndarray) -> np.ndarray:
        """The frame at depth resolution (the novel views' source image)."""
        dcam = self._depth_cams[name]
        return resize_to(img, dcam.height, dcam.width)

    def _mask_a(self, occ_pts, flags):
        """(camera A's full-size occluder mask, read-only as it is kept for the scan, or None; ms)."""
        t0 = time.perf_counter()
        rig = self.rig
        mask_a = self._stage(
            "occluder",
            flags,
            occluder_mask,
            occ_pts,
            rig.camera(self.camera_a),
            config=self._occ_cfg,
            boxes=rig.occluders,
        )
        if mask_a is not None:
            mask_a.setflags(
                write=False
            )  # kept for the scan: read-only, so its geometry is cached by identity
        return mask_a, _ms(t0)

    def _camera_work(
        self, name, pts_lidar, times, occ, occ_pts, plane, cur, flags, image=None, frame_ns=None
    ):
        """One camera's share of the scan work: projection (with ``frame_ns``, of the points moved to that time by
        the ego-motion), pierce-through removal, ground seeds, occluder mask at depth resolution, and with ``image``
        (the frame the scan arrived with) the depth completion. Returns (sparse depth or None, mask or None,
        counts, ms per stage, points removed, (small frame, dense) or None)."""
        rig, en, dcam = self.rig, self.enabled, self._depth_cams[name]
        counts: dict[str, int] = {}
        ms = {"project": 0.0, "pierce": 0.0, "ground": 0.0, "occluder": 0.0}
        removed = 0
        use, tt, fixed = pts_lidar, times, occ
        if occ is not None and name == self.camera_a:
            use, tt, fixed = pts_lidar[~occ], times[~occ], None  # depth of what lies behind the occluder
        t0 = time.perf_counter()
        traj = self._traj
        if frame_ns is not None and traj is not None and use.shape[0]:
            moved = self._stage(
                "motion", flags, points_at_time, use, tt, traj, self.lidar.rig_from_lidar, frame_ns, fixed
            )
            if moved is not None:
                use = moved.astype(np.float32)
                counts[f"{name}_motion_compensated"] = 1
        proj = self._stage("project", flags, project_scan, use, dcam, self._camera_from_lidar[name], tt)
        ms["project"] += _ms(t0)
        if proj is None:
            return None, None, counts, ms, 0, None
        counts[f"{name}_projected"] = proj.n_pixels
        counts[f"{name}_behind"] = proj.n_behind
        if proj.no_overlap and cur is not None and pts_lidar.shape[0]:
            flags.append(f"no_lidar_overlap: {name}")
        sparse = proj.depth
        t0 = time.perf_counter()
        if en["pierce"]:
            pr = self._stage("pierce", flags, remove_pierce_through, sparse, self._pierce[name])
            if pr is not None:
                sparse = pr.depth
                removed += pr.n_removed
        if en["pierce"] and occ is not None and name != self.camera_a:
            present = {
                k: b
                for k, b in rig.occluders.items()
                if int(points_in_occluders(occ_pts, [b], self._occ_cfg.point_margin_m).sum())
                >= self._occ_cfg.min_points
            }
            if present:  # points behind the occluder as this camera sees it (the lidar may barely see it)
                pb = self._stage("pierce", flags, remove_behind_boxes, sparse, dcam, present)
                if pb is not None:
                    sparse = pb.depth
                    removed += pb.n_removed
        ms["pierce"] += _ms(t0)
        if plane is not None:
            t0 = time.perf_counter()
            if sparse is proj.depth:
                sparse = sparse.copy()
            grid = normalised_grid(rig.camera(name), dcam.height, dcam.width)
            seeds = self._stage("ground", flags, seed_ground, sparse, dcam, grid, plane)
            counts[f"{name}_ground_seeds"] = int(seeds or 0)
            ms["ground"] += _ms(t0)
        mask = None
        if occ_pts.shape[0]:
            t0 = time.perf_counter()
            mask = self._stage(
                "occluder",
                flags,
                occluder_mask,
                occ_pts,
                rig.camera(name),
                dcam.height,
                dcam.width,
                self._occ_cfg,
                rig.occluders,
            )
            ms["occluder"] += _ms(t0)
        completed = None
        if image is not None:
            t0 = time.perf_counter()
            ignore = mask if name == self.camera_a else None
            completed = self._stage("complete", flags, self._complete_one, name, image, sparse, ignore, True)
            ms["complete"] = _ms(t0)
        return sparse, mask, counts, ms, removed, completed

    def _ego_scan(self, scan: Scan, flags: list[str]) -> bool:
        """Give the scan to the ego-motion (odometry registers it); whether the machine moves at its time. The
        trajectory the scan's points are moved with is kept for its work (``_traj``)."""
        ego = self.ego
        try:
            pose = ego.add_scan(scan)
            traj = ego.trajectory
        except Exception as exc:  # a live pipeline never dies of one scan
            self.errors["motion"] = self.errors.get("motion", 0) + 1
            flags.append(f"motion_failed: {type(exc).__name__}: {exc}")
            pose, traj = None, None
        if pose is None or traj is None or len(traj) < 2:
            self._traj = None
            flags.append(f"ego_motion_unknown: {ego.source} gives no motion at scan {scan.seq}")
            return False
        self._traj = traj
        v, w = traj.velocity_at(scan.capture_ns)
        return bool(
            np.linalg.norm(v) > self.STANDING_M_S or np.degrees(np.linalg.norm(w)) > self.STANDING_DEG_S
        )

    def _scan_work(
        self,
        cur: Scan | None,
        stage_ms: dict[str, float],
        images: Mapping | None = None,
        frame_times: Mapping[str, int] | None = None,
    ) -> dict:
        """Everything that depends on the scan only (not on the frames): done once per scan and kept.

        Rig-frame points, the occluder's points and masks, the ground plane, and per camera the projected,
        de-pierced and ground-seeded sparse depth. Stage times are added to ``stage_ms`` when computed.
        """
        en = self.enabled
        key = (
            None if cur is None else (cur.seq, cur.capture_ns, id(cur)),
            en["occluder"],
            en["pierce"],
            en["ground"],
        )
        if self._work is not None and self._work_key == key:
            return self._work
        rig, flags, counts = self.rig, [], {}
        if cur is None:
            flags.append("no_scan")
            pts_lidar = np.zeros((0, 3), np.float32)
            times = np.zeros(0, np.int64)
        else:
            pts_lidar, times = cur.points, cur.time_ns
        counts["scan_points"] = int(pts_lidar.shape[0])
        if pts_lidar.shape[0] == 0 and cur is not None:
            flags.append("empty_scan")
        t0 = time.perf_counter()
        use_boxes = en["occluder"] and bool(rig.occluders)
        pts_all, finite, occ_all = lidar_points_in_rig(
            pts_lidar,
            self.lidar.rig_from_lidar,
            rig.occluders if use_boxes else None,
            self._occ_cfg.point_margin_m,
        )
        if not finite.all():
            counts["scan_nonfinite"] = int((~finite).sum())
        occ = occ_all if use_boxes else None
        counts["occluder_points"] = 0 if occ is None else int(occ.sum())
        occ_pts = pts_all[occ] if occ is not None else np.zeros((0, 3))
        stage_ms["occluder"] += _ms(t0)

        t0 = time.perf_counter()
        plane = None
        if en["ground"] and cur is not None:
            # the finite points outside the occluder (pts_all is NaN where a point is not finite)
            plane = self._stage(
                "ground", flags, fit_ground_plane, pts_all, select=None if occ is None else ~occ
            )
            if plane is None and pts_lidar.shape[0]:
                flags.append("no_ground_plane")
        stage_ms["ground"] += _ms(t0)

        sparse_by_cam: dict[str, np.ndarray] = {}
        masks_small: dict[str, np.ndarray] = {}
        # per camera (in parallel threads: the kernels release the GIL), and camera A's full-size occluder mask;
        # each camera's depth is completed in the same job, guided by the frame the scan arrived with
        guides = {} if images is None or self.config.depth_per_frame else images
        at = frame_times if self._traj is not None and cur is not None and frame_times else {}
        jobs = {
            name: (
                self._camera_work,
                (name, pts_lidar, times, occ, occ_pts, plane, cur, flags, guides.get(name), at.get(name)),
            )
            for name in rig.cameras
        }
        if counts["occluder_points"]:
            jobs[None] = (self._mask_a, (occ_pts, flags))
        done = self._stage_many("scan", flags, jobs)
        mask_a, ms_a = done.pop(None, (None, 0.0))
        stage_ms["occluder"] += ms_a
        removed_total = 0
        parallel = self.config.threads > 1 and len(jobs) > 1
        per_stage: dict[str, list[float]] = {}
        for name in rig.cameras:
            if name not in done:
                continue
            sparse, mask, cam_counts, ms, removed, completed = done[name]
            counts.update(cam_counts)
            if completed is not None:
                self._fresh_smalls[name], dense = completed
                if dense is not None:
                    self._dense[name] = (key, dense)
            removed_total += removed
            for stage, v in ms.items():
                per_stage.setdefault(stage, []).append(v)
            if sparse is not None:
                sparse_by_cam[name] = sparse
            if mask is not None:
                masks_small[name] = mask
        for stage, v in per_stage.items():  # cameras side by side: the slowest camera's time of each stage
            stage_ms[stage] += max(v) if parallel else sum(v)
        counts["pierce_removed"] = removed_total
        self._plane = plane
        self._work = {
            "counts": counts,
            "flags": flags,
            "sparse": sparse_by_cam,
            "masks_small": masks_small,
            "mask_a": mask_a,
        }
        self._work_key = key
        return self._work

    def _occluder(self, images, depths, work, flags, counts):
        """(camera A's frame with its occluder refilled from B, A's occluder mask); A's frame as is without one."""
        rig = self.rig
        augmented = images.get(self.camera_a)
        mask_a = None
        if augmented is not None and work["mask_a"] is not None:
            mask_a = work["mask_a"]
            masks_small = work["masks_small"]
            if self.camera_a in depths:
                b = self.camera_b
                have_b = b is not None and b in images and b in depths
                res = self._stage(
                    "occluder",
                    flags,
                    remove_occluder,
                    augmented,
                    rig.camera(self.camera_a),
                    depths[self.camera_a],
                    mask_a,
                    images[b] if have_b else None,
                    rig.camera(b) if have_b else None,
                    depths[b] if have_b else None,
                    masks_small.get(b) if have_b else None,
                    self._occ_cfg,
                    self._refill,
                )
                if res is not None:
                    augmented = res.image
                    counts["occluder_pixels"] = res.n_refilled + res.n_unseen
                    counts["occluder_refilled"] = res.n_refilled
                    counts["occluder_unseen"] = res.n_unseen
                if not have_b:
                    flags.append("occluder_no_helper_camera")
        return augmented, mask_a

    def _novel_sources(self, images, smalls, augmented, mask_a) -> dict[str, np.ndarray]:
        """Each camera's frame at depth resolution; camera A's with its occluder refilled."""
        srcs = {n: smalls.get(n, im) for n, im in images.items()}
        if augmented is not None and mask_a is not None:
            dcam = self._depth_cams[self.camera_a]
            srcs[self.camera_a] = resize_to(augmented, dcam.height, dcam.width)
        return srcs

    def process(self, frames: Mapping[str, Frame | None], scan: Scan | None = None) -> ViewResult:
        """One output frame from the latest frame of each camera and the newest scan (``None``: reuse the last)."""
        t_total = time.perf_counter()
        flags: list[str] = []
        stage_ms = {s: 0.0 for s in STAGES}
        counts: dict[str, int] = {}
        # a frame captured with another rig (Frame.rig: per-frame calibration) re-targets the pipeline first
        new_rig = self.rig_of(frames)
        if new_rig is not self.rig:
            try:
                self.set_rig(new_rig)
                counts["rig_changed"] = 1
            except Exception as exc:  # a rig it cannot use: go on with the old one, say so
                self.errors["rig"] = self.errors.get("rig", 0) + 1
                flags.append(f"rig_failed: {type(exc).__name__}: {exc}")
        rig, cfg, en = self.rig, self.config, self.enabled

        # frames: keep those of the rig's cameras with the right shape
        images: dict[str, np.ndarray] = {}
        frame_times: dict[str, int] = {}
        frame_ns = None
        for name, spec in rig.cameras.items():
            fr = frames.get(name) if frames is not None else None
            if fr is None:
                flags.append(f"missing_frame: {name}")
                continue
            if isinstance(fr, Frame) and fr.rig is not None and fr.rig is not rig:
                flags.append(
                    f"other_rig_frame: {name} was captured with rig {fr.rig.name!r}, not {rig.name!r}"
                )
                continue
            img = fr.image if isinstance(fr, Frame) else np.asarray(fr)
            if img.shape != (spec.model.height, spec.model.width, 3) or img.dtype != np.uint8:
                flags.append(
                    f"bad_frame: {name} is {img.shape} {img.dtype}, expected "
                    f"({spec.model.height}, {spec.model.width}, 3) uint8"
                )
                continue
            images[name] = img
            if isinstance(fr, Frame):
                frame_ns = fr.capture_ns if frame_ns is None else max(frame_ns, fr.capture_ns)
                frame_times[name] = fr.capture_ns

        # 1. temporal filter (only when a new scan arrives)
        t0 = time.perf_counter()
        moving = False
        if scan is not None and self.ego is not None:
            moving = self._ego_scan(scan, flags)
        if scan is not None:
            if en["filter"] and moving:  # the filter assumes a standing rig: a scan taken on the move passes
                self.filter.reset()
                self._scan = scan
                self._scan_counts = {"filter_bypassed_moving": 1}
            elif en["filter"]:
                fs = self._stage("filter", flags, self.filter.update, scan)
                if fs is not None:
                    self._scan = fs.scan
                    self._scan_counts = {
                        "scan_invalid": fs.n_invalid,
                        "scan_unindexed": fs.n_unindexed,
                        "filter_resets": fs.n_reset,
                        "filter_filled": fs.n_filled,
                    }
                else:
                    self._scan = scan
            else:
                self._scan = scan
                self._scan_counts = {}
        stage_ms["filter"] = _ms(t0)
        counts.update(self._scan_counts)
        cur = self._scan
        if cur is not None and frame_ns is not None and frame_ns - cur.capture_ns > cfg.max_scan_age_ms * 1e6:
            flags.append(f"stale_scan: {(frame_ns - cur.capture_ns) / 1e6:.0f} ms old")
        # 2-3. projection, pierce-through removal, ground seeds, occluder masks: once per scan
        self._fresh_smalls = {}
        work = self._scan_work(cur, stage_ms, images, frame_times)
        counts.update(work["counts"])
        flags.extend(work["flags"])
        masks_small: dict[str, np.ndarray] = work["masks_small"]

        # 4. per camera: complete the (cached) sparse depth, guided by this frame's image, once per scan unless
        # depth_per_frame (cameras in parallel threads: the numba kernels and OpenCV release the GIL)
        depths: dict[str, np.ndarray] = {}
        smalls: dict[str, np.ndarray] = {}  # frames at depth resolution, shared with the novel views
        t0 = time.perf_counter()
        jobs = {}
        key = self._work_key
        for name, img in images.items():
            sparse = work["sparse"].get(name)
            if sparse is None:
                continue
            kept = self._dense.get(name)
            if not cfg.depth_per_frame and kept is not None and kept[0] == key:
                depths[name] = kept[1]
                if name in self._fresh_smalls:  # completed by the scan work just now
                    smalls[name] = self._fresh_smalls[name]
                elif not (name == self.camera_a and work["mask_a"] is not None):
                    # (camera A's novel-view source is its refilled frame, resized after the occluder stage)
                    jobs[name] = (self._small, (name, img))
                continue
            ignore = masks_small.get(name) if name == self.camera_a else None
            jobs[name] = (self._complete_one, (name, img, sparse, ignore, cfg.threads > 1))
        for name, res in self._stage_many("complete", flags, jobs).items():
            if isinstance(res, tuple):
                smalls[name], dense = res
                if dense is not None:
                    depths[name] = dense
                    self._dense[name] = (key, dense)
            else:
                smalls[name] = res
        for name in list(self._dense):
            if name not in work["sparse"]:
                del self._dense[name]
        stage_ms["complete"] += _ms(t0)

        # 5. occluder removal in camera A
        t0 = time.perf_counter()
        augmented, mask_a = self._occluder(images, depths, work, flags, counts)
        stage_ms["occluder"] += _ms(t0)
        # 6. novel views (in parallel threads when threads > 1)
        novel = {}
        t0 = time.perf_counter()
        if en["novel"] and depths:
            srcs = self._novel_sources(images, smalls, augmented, mask_a)
            skip = {n: m for n, m in masks_small.items() if n != self.camera_a}
            if self.backend == "gpu":
                jobs = {
                    vname: (gpu_render, (rig, srcs, depths, vcam, cfg.render, skip))
                    for vname, vcam in self.novel_cameras.items()
                }
            else:  # between scans only the colours change: each view keeps its splats' geometry
                jobs = {
                    vname: (
                        render,
                        (rig, srcs, depths, vcam, cfg.render, skip, self._splats.setdefault(vname, {})),
                    )
                    for vname, vcam in self.novel_cameras.items()
                }
            for vname, rr in self._stage_many("novel", flags, jobs).items():
                novel[vname] = rr.image
                counts[f"novel_{vname}_holes"] = rr.n_holes
        stage_ms["novel"] = _ms(t0)
        stage_ms["depth"] = sum(stage_ms[k] for k in ("filter", "project", "pierce", "ground", "complete"))
        stage_ms["total"] = _ms(t_total)
        self.frames_processed += 1
        return ViewResult(
            augmented=augmented,
            novel=novel,
            depths=depths,
            occluder_mask=mask_a,
            stage_ms=stage_ms,
            counts=counts,
            flags=[Flag(f) for f in flags],
            scan_seq=None if cur is None else cur.seq,
            frame_ns=frame_ns,
        )
