"""ViewPipeline: per frame, on the latest data only, one augmented view and the novel views, with stage timing.

    pipe = ViewPipeline(rig, PipelineConfig())          # warms numba up (compiled kernels load from the cache)
    result = pipe.process({"cam_a": frame_a, "cam_b": frame_b}, scan)   # scan may be None: the last one is used
    result.augmented, result.novel["behind"], result.depths["cam_a"], result.stage_ms, result.counts, result.flags
    pipe.set_novel_pose("behind", rig_from_camera)        # move a virtual camera
    pipe.enabled["occluder"] = False                      # toggle an augmentation or stage

Stages: ``filter`` (per-ray temporal filter, once per new scan), ``project``, ``pierce``, ``ground`` and
``complete`` (the scan's products, :mod:`teleview.depth.scan_products`, made once per scan), ``occluder`` (camera
A's occluder refilled from camera B) and ``novel`` (virtual cameras): :mod:`teleview.views.frame_stages`, per frame.

A frame that carries another rig (``Frame.rig``: KITTI object frames) re-targets the pipeline first
(:meth:`ViewPipeline.set_rig`, ``counts["rig_changed"]``). On a moving machine give it an ego-motion
(``ego=EgoMotion(...)``): each scan's points are moved to the capture time of each camera's frame (points on the
occluder, which moves with the machine, stay), and the temporal filter lets a scan taken on the move pass.

Bad input never raises in :meth:`ViewPipeline.process`: a missing frame, an empty or non-finite scan, a camera
the lidar does not see or a stage that fails is reported in ``flags`` and ``counts`` and the rest goes on.
"""

from __future__ import annotations

import time
from collections.abc import Mapping

import numpy as np

from teleview.depth import TemporalFilter
from teleview.depth.scan_intake import take_scan
from teleview.depth.scan_products import (
    ScanProducts,
    frame_depths,
    products_key,
    scan_products,
    warm_up_inputs,
)
from teleview.depth.stages import StageRunner, elapsed_ms, timed
from teleview.geometry import CameraModel
from teleview.motion import EgoMotion
from teleview.rig import Rig
from teleview.sensors import Frame, Scan

from .allocator import tune_allocator
from .frame_stages import augment_camera_a, novel_views
from .gpu import resolve_backend
from .novel import default_novel_cameras
from .pipeline_io import STAGES, Flag, PipelineConfig, ViewResult, frame_images, scan_context

__all__ = [
    "Flag",
    "PipelineConfig",
    "ViewPipeline",
    "ViewResult",
    "STAGES",
    "default_novel_cameras",
    "tune_allocator",
]


class ViewPipeline:
    """All view-generation stages for one rig. Not thread-safe: one caller feeds it frames in time order.

    ``products``: the :class:`~teleview.depth.scan_products.ScanProducts` of the scan in use (None before the
    first frame); ``errors``: stage name -> how many times it failed."""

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
        self.backend = resolve_backend(config.backend)
        self.enabled: dict[str, bool] = {s: True for s in STAGES}
        self.rig_changes = 0
        self.runner = StageRunner(config.threads)
        self._bind(rig)
        self.frames_processed = 0
        if warm_up:
            self.warm_up()

    @property
    def errors(self) -> dict[str, int]:
        return self.runner.errors

    @property
    def rig(self) -> Rig:
        return self.scan_context.rig

    @property
    def camera_a(self) -> str:
        return self.scan_context.camera_a

    @property
    def lidar(self):
        return self.scan_context.lidar

    def _bind(self, rig: Rig) -> None:
        """Everything that depends on the rig; the lidar history and every per-scan cache start empty."""
        config = self.config
        ctx, camera_b = scan_context(rig, config, self.backend)
        # nothing above changed the pipeline: a rig it cannot use leaves it as it was
        self.scan_context, self.camera_b = ctx, camera_b
        self.filter = TemporalFilter.for_lidar(self.lidar, config.filter)
        self.novel_cameras: dict[str, CameraModel] = default_novel_cameras(
            rig, self.camera_a, config.novel_scale
        )
        self._forget_scans()

    def _forget_scans(self) -> None:
        self._scan: Scan | None = None
        self._scan_counts: dict[str, int] = {}
        #: the ego-motion's trajectory for the current scan's work (None: the rig is taken as standing)
        self._traj = None
        self.products: ScanProducts | None = None
        #: camera -> (the products' key it was completed for, dense depth)
        self._dense: dict[str, tuple[tuple, np.ndarray]] = {}
        #: novel view -> its splat cache (views.novel.splat_camera)
        self._splats: dict[str, dict] = {}
        #: the occluder refill's geometry (views.occluder.remove_occluder)
        self._refill: dict = {}
        #: camera -> its frame at depth resolution, made this frame by the scan's completion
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
        return self.scan_context.depth_cams[name]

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
    _SCAN_STATE = ("_scan", "_scan_counts", "products", "_dense", "_splats", "_refill")

    def handoff(self) -> dict:
        """This pipeline's state of its last scan (the scan, its products, completed depths and the views' kept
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
        self._forget_scans()

    def warm_up(self) -> None:
        """Run every stage once on synthetic data of the real sizes, so no frame of the stream waits for numba."""
        state = (self.filter, self._scan, self.frames_processed)
        self.filter = TemporalFilter.for_lidar(self.lidar, self.config.filter)
        frames, scans = warm_up_inputs(self.rig, self.lidar, self.filter.beams, self.filter.columns)
        for scan in scans:
            self.process(frames, scan)
        self.process(frames, None)  # a frame between scans: the kept depth and splats
        self.filter, self._scan, self.frames_processed = state
        self.products, self._dense, self._splats, self._refill = None, {}, {}, {}

    # -- the loop ---------------------------------------------------------------------------------------------
    def _products(self, cur, stage_ms, images, frame_times) -> ScanProducts:
        """The products of scan ``cur``: kept while the scan and the stages switched on stay the same, else made
        now (each camera's depth completed with its frame in ``images`` unless ``depth_per_frame``)."""
        key = products_key(cur, self.enabled)
        if self.products is not None and self.products.key == key:
            return self.products
        guides = {} if images is None or self.config.depth_per_frame else images
        traj = self._traj if cur is not None else None
        p = scan_products(self.scan_context, cur, self.runner, self.enabled, traj, guides, frame_times)
        for stage, ms in p.stage_ms.items():
            stage_ms[stage] += ms
        for name, (small, dense) in p.completed.items():
            self._fresh_smalls[name] = small
            if dense is not None:
                self._dense[name] = (key, dense)
        self.products = p
        return p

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
        images, frame_times = frame_images(self.rig, frames, flags)
        frame_ns = max(frame_times.values()) if frame_times else None
        if scan is not None:  # 1. a new scan: the ego-motion takes it, the temporal filter cleans it
            with timed(stage_ms, "filter"):
                got = take_scan(scan, self.filter, self.ego, self.enabled["filter"], self.runner, flags)
            self._scan, self._traj = got.scan, got.trajectory
            if got.counts is not None:
                self._scan_counts = got.counts
        counts.update(self._scan_counts)
        cur = self._scan
        age_ms = None if cur is None or frame_ns is None else (frame_ns - cur.capture_ns) / 1e6
        if age_ms is not None and age_ms > self.config.max_scan_age_ms:
            flags.append(f"stale_scan: {age_ms:.0f} ms old")
        # 2-3. the scan's products (projection, pierce-through, ground seeds, occluder masks): once per scan
        self._fresh_smalls = {}
        products = self._products(cur, stage_ms, images, frame_times)
        counts.update(products.counts)
        flags.extend(products.flags)
        run, ctx, fc = self.runner, self.scan_context, (flags, counts)
        with timed(stage_ms, "complete"):  # 4. the dense depths: the scan's, or completed for this frame
            kept, fresh, per_frame = self._dense, self._fresh_smalls, self.config.depth_per_frame
            depths, smalls = frame_depths(ctx, run, products, images, kept, fresh, per_frame, flags)
        with timed(stage_ms, "occluder"):  # 5. occluder removal in camera A
            augmented, mask_a = augment_camera_a(
                run, *fc, ctx, self.camera_b, images, depths, products, self._refill
            )
        novel = {}
        with timed(stage_ms, "novel"):  # 6. novel views
            if self.enabled["novel"] and depths:
                views = (self.novel_cameras, self.config.render, self._splats)
                inputs = (images, smalls, depths, augmented, mask_a, products)
                novel = novel_views(run, *fc, ctx, *views, *inputs)
        stage_ms["depth"] = sum(stage_ms[k] for k in ("filter", "project", "pierce", "ground", "complete"))
        stage_ms["total"] = elapsed_ms(t_total)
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
