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

import numpy as np

from teleview.depth import TemporalFilter
from teleview.depth.scan_products import ScanContext, ScanProducts, products_key, scan_products
from teleview.depth.stages import StageRunner, elapsed_ms, timed
from teleview.geometry import CameraModel, invert, transform_points
from teleview.motion import EgoMotion
from teleview.rig import Rig
from teleview.sensors import Frame, Scan

from .allocator import tune_allocator
from .gpu import render as gpu_render
from .gpu import resolve_backend
from .novel import default_novel_cameras, render
from .occluder import remove_occluder
from .pipeline_io import STAGES, Flag, PipelineConfig, ViewResult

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
        ctx = ScanContext.for_rig(
            rig,
            camera_a,
            lidar,
            config.depth_scale,
            config.pierce,
            config.occluder,
            config.completion,
            config.completion_config,
            self.backend,
        )
        # nothing above changed the pipeline: a rig it cannot use leaves it as it was
        self.rig, self.camera_a, self.camera_b, self.lidar, self.scan_context = (
            rig,
            camera_a,
            camera_b,
            lidar,
            ctx,
        )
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
        self.products, self._dense, self._splats, self._refill = None, {}, {}, {}

    # -- the loop ---------------------------------------------------------------------------------------------
    def _ego_scan(self, scan: Scan, flags: list[str]) -> bool:
        """Give the scan to the ego-motion (odometry registers it); whether the machine moves at its time. The
        trajectory the scan's points are moved with is kept for its products (``_traj``)."""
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

    def _filter_scan(self, scan: Scan | None, flags: list[str]) -> None:
        """A new scan through the temporal filter (bypassed on the move); ``_scan`` is the scan the views use."""
        if scan is None:
            return
        moving = self.ego is not None and self._ego_scan(scan, flags)
        if (
            self.enabled["filter"] and moving
        ):  # the filter assumes a standing rig: a scan taken on the move passes
            self.filter.reset()
            self._scan, self._scan_counts = scan, {"filter_bypassed_moving": 1}
        elif self.enabled["filter"]:
            fs = self.runner.one("filter", flags, self.filter.update, scan)
            if fs is None:
                self._scan = scan
                return
            self._scan = fs.scan
            self._scan_counts = {
                "scan_invalid": fs.n_invalid,
                "scan_unindexed": fs.n_unindexed,
                "filter_resets": fs.n_reset,
                "filter_filled": fs.n_filled,
            }
        else:
            self._scan, self._scan_counts = scan, {}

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

    def _frames(self, frames, flags) -> tuple[dict[str, np.ndarray], dict[str, int]]:
        """The images of the rig's cameras with the right shape, and their capture times (ns)."""
        images: dict[str, np.ndarray] = {}
        frame_times: dict[str, int] = {}
        for name, spec in self.rig.cameras.items():
            fr = frames.get(name) if frames is not None else None
            if fr is None:
                flags.append(f"missing_frame: {name}")
                continue
            if isinstance(fr, Frame) and fr.rig is not None and fr.rig is not self.rig:
                flags.append(
                    f"other_rig_frame: {name} was captured with rig {fr.rig.name!r}, not {self.rig.name!r}"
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
                frame_times[name] = fr.capture_ns
        return images, frame_times

    def _depths(self, images, products: ScanProducts, flags) -> tuple[dict, dict]:
        """(camera -> dense depth, camera -> frame at depth resolution): the scan's completed depths, or completed
        now (``depth_per_frame``, or a camera the scan's completion did not get a frame of)."""
        cfg, ctx, key = self.config, self.scan_context, products.key
        depths: dict[str, np.ndarray] = {}
        smalls: dict[str, np.ndarray] = {}  # frames at depth resolution, shared with the novel views
        jobs = {}
        for name, img in images.items():
            sparse = products.sparse.get(name)
            if sparse is None:
                continue
            kept = self._dense.get(name)
            if not cfg.depth_per_frame and kept is not None and kept[0] == key:
                depths[name] = kept[1]
                if name in self._fresh_smalls:  # completed with the scan's products just now
                    smalls[name] = self._fresh_smalls[name]
                elif not (name == self.camera_a and products.mask_a is not None):
                    # (camera A's novel-view source is its refilled frame, resized after the occluder stage)
                    jobs[name] = (ctx.small, (name, img))
                continue
            ignore = products.masks_small.get(name) if name == self.camera_a else None
            jobs[name] = (ctx.complete, (name, img, sparse, ignore, cfg.threads > 1))
        for name, res in self.runner.many("complete", flags, jobs).items():
            if isinstance(res, tuple):
                smalls[name], dense = res
                if dense is not None:
                    depths[name] = dense
                    self._dense[name] = (key, dense)
            else:
                smalls[name] = res
        for name in list(self._dense):
            if name not in products.sparse:
                del self._dense[name]
        return depths, smalls

    def _occluder(self, images, depths, products: ScanProducts, flags, counts):
        """(camera A's frame with its occluder refilled from B, A's occluder mask); A's frame as is without one."""
        rig, a, b = self.rig, self.camera_a, self.camera_b
        augmented, mask_a = images.get(a), products.mask_a
        if augmented is None or mask_a is None:
            return augmented, None
        if a in depths:
            have_b = b is not None and b in images and b in depths
            res = self.runner.one(
                "occluder",
                flags,
                remove_occluder,
                augmented,
                rig.camera(a),
                depths[a],
                mask_a,
                images[b] if have_b else None,
                rig.camera(b) if have_b else None,
                depths[b] if have_b else None,
                products.masks_small.get(b) if have_b else None,
                self.scan_context.occluder,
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

    def _novel(
        self, images, smalls, depths, augmented, mask_a, products: ScanProducts, flags, counts
    ) -> dict:
        """The novel views (side by side in the runner's threads), splatted from each camera's frame at depth
        resolution (camera A's with its occluder refilled); the other cameras' occluder pixels are not splatted."""
        cfg = self.config
        srcs = {n: smalls.get(n, im) for n, im in images.items()}
        if augmented is not None and mask_a is not None:
            srcs[self.camera_a] = self.scan_context.small(self.camera_a, augmented)
        skip = {n: m for n, m in products.masks_small.items() if n != self.camera_a}
        if self.backend == "gpu":
            jobs = {
                vname: (gpu_render, (self.rig, srcs, depths, vcam, cfg.render, skip))
                for vname, vcam in self.novel_cameras.items()
            }
        else:  # between scans only the colours change: each view keeps its splats' geometry
            jobs = {
                vname: (
                    render,
                    (self.rig, srcs, depths, vcam, cfg.render, skip, self._splats.setdefault(vname, {})),
                )
                for vname, vcam in self.novel_cameras.items()
            }
        novel = {}
        for vname, rr in self.runner.many("novel", flags, jobs).items():
            novel[vname] = rr.image
            counts[f"novel_{vname}_holes"] = rr.n_holes
        return novel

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
        images, frame_times = self._frames(frames, flags)
        frame_ns = max(frame_times.values()) if frame_times else None
        with timed(stage_ms, "filter"):  # 1. the temporal filter, when a new scan arrives
            self._filter_scan(scan, flags)
        counts.update(self._scan_counts)
        cur = self._scan
        if (
            cur is not None
            and frame_ns is not None
            and frame_ns - cur.capture_ns > self.config.max_scan_age_ms * 1e6
        ):
            flags.append(f"stale_scan: {(frame_ns - cur.capture_ns) / 1e6:.0f} ms old")
        # 2-3. the scan's products (projection, pierce-through, ground seeds, occluder masks): once per scan
        self._fresh_smalls = {}
        products = self._products(cur, stage_ms, images, frame_times)
        counts.update(products.counts)
        flags.extend(products.flags)
        with timed(stage_ms, "complete"):  # 4. the dense depths: the scan's, or completed for this frame
            depths, smalls = self._depths(images, products, flags)
        with timed(stage_ms, "occluder"):  # 5. occluder removal in camera A
            augmented, mask_a = self._occluder(images, depths, products, flags, counts)
        novel = {}
        with timed(stage_ms, "novel"):  # 6. novel views
            if self.enabled["novel"] and depths:
                novel = self._novel(images, smalls, depths, augmented, mask_a, products, flags, counts)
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
