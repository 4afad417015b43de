"""One scan's products for the views: everything that depends on the scan and the rig, not on the frames, made
once per scan and kept until the next.

    ctx = ScanContext.for_rig(rig, "cam_a", rig.lidar("lidar"), depth_scale=0.5)
    products = scan_products(ctx, scan, StageRunner(), enabled, guides={"cam_a": image_a, "cam_b": image_b})
    products.sparse["cam_b"], products.masks_small["cam_b"], products.mask_a, products.completed["cam_a"]

Per camera (side by side in the runner's threads): the scan projected at the depth resolution (with a trajectory,
its points first moved to the capture time of that camera's frame), pierce-through removed (and, for the cameras
other than A, whatever lies behind an occluder the lidar sees), ground seeds from the scan's ground plane, the
occluder mask at the depth resolution, and with a guide frame the completed depth. Camera A's sparse depth is that
of what lies behind its occluder (the occluder's own points left out), and its full-size occluder mask is made once.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field, replace
from typing import NamedTuple

import numpy as np

from teleview.geometry import CameraModel, invert, normalised_grid, resize_to, transform_points
from teleview.motion import points_at_time
from teleview.rig import Rig
from teleview.sensors import Frame, Scan

from .completion import CompletionConfig, complete
from .ground import GroundPlane, fit_ground_plane, seed_ground
from .occluders import OccluderConfig, lidar_points_in_rig, occluder_mask, points_in_occluders
from .pierce import PierceConfig, remove_behind_boxes, remove_pierce_through, window_for
from .projection import project_scan
from .stages import StageRunner, timed

__all__ = ["ScanContext", "ScanProducts", "scan_products", "products_key", "frame_depths", "warm_up_inputs"]


@dataclass(frozen=True, eq=False)
class ScanContext:
    """What the per-scan work needs from the rig and the configuration: camera A (the one whose occluder is
    removed), the lidar, each camera at the depth resolution (``depth_cams``) with its camera_from_lidar and
    pierce-through window, the occluder settings, the completion method and its settings, and the backend
    (``"cpu"`` or ``"gpu"``)."""

    rig: Rig
    camera_a: str
    lidar: object
    depth_cams: dict[str, CameraModel]
    camera_from_lidar: dict[str, np.ndarray]
    pierce: dict[str, PierceConfig]
    occluder: OccluderConfig
    completion: str = "guided"
    completion_config: CompletionConfig = field(default_factory=CompletionConfig)
    backend: str = "cpu"

    @classmethod
    def for_rig(
        cls,
        rig: Rig,
        camera_a: str,
        lidar,
        depth_scale: float = 0.5,
        pierce: PierceConfig | None = None,
        occluder: OccluderConfig | None = None,
        completion: str = "guided",
        completion_config: CompletionConfig | None = None,
        backend: str = "cpu",
    ) -> ScanContext:
        """The context of ``rig`` with depth at ``depth_scale`` of each camera's resolution; ``pierce`` and
        ``occluder`` None: windows sized from the lidar's angular resolution as each camera sees it. The ray grids
        the frames need are computed here, once."""
        s = depth_scale
        depth_cams = {n: spec.model.scaled(s) if s != 1 else spec.model for n, spec in rig.cameras.items()}
        geom = (lidar.columns, lidar.beams, lidar.vertical_fov_deg)
        if occluder is None:
            p = window_for(rig.camera(camera_a), *geom)
            occluder = OccluderConfig(close_px=(p.half_width_px, p.half_height_px))
        for n, spec in rig.cameras.items():
            normalised_grid(spec.model, spec.model.height, spec.model.width)
            normalised_grid(spec.model, depth_cams[n].height, depth_cams[n].width)
        return cls(
            rig=rig,
            camera_a=camera_a,
            lidar=lidar,
            depth_cams=depth_cams,
            camera_from_lidar={n: c.camera_from_world @ lidar.rig_from_lidar for n, c in depth_cams.items()},
            pierce={n: pierce or window_for(c, *geom) for n, c in depth_cams.items()},
            occluder=occluder,
            completion=completion,
            completion_config=completion_config or CompletionConfig(),
            backend=backend,
        )

    def small(self, name: str, image: np.ndarray) -> np.ndarray:
        """Camera ``name``'s frame at the depth resolution."""
        dcam = self.depth_cams[name]
        return resize_to(image, dcam.height, dcam.width)

    def complete(
        self, name: str, image: np.ndarray, sparse: np.ndarray, ignore: np.ndarray | None, threaded: bool
    ) -> tuple[np.ndarray, np.ndarray]:
        """(frame at depth resolution, dense depth (h, w) float32 metres) of camera ``name``, guided by
        ``image``; ``ignore`` marks guide pixels whose colour is not used (the occluder in camera A);
        ``threaded``: the cameras already run side by side, so the completion itself stays in one thread."""
        small = self.small(name, image)
        ccfg = self.completion_config
        if threaded and ccfg.threads != 1:
            ccfg = replace(ccfg, threads=1)
        if self.backend == "gpu":
            from .gpu import complete as completer
        else:
            completer = complete
        dense = completer(
            sparse,
            small,
            method=self.completion,
            config=ccfg,
            ignore_colour=ignore if self.completion == "guided" else None,
        )
        return small, dense


@dataclass(frozen=True, eq=False)
class ScanProducts:
    """One scan's products (see the module's docstring). ``key``: what they were made from (the scan and the
    stages switched on), so a caller knows when they are still valid; ``sparse``, ``masks_small`` camera ->
    (h, w) at the depth resolution; ``mask_a`` camera A's full-size occluder mask (read-only) or None;
    ``completed`` camera -> (frame at depth resolution, dense depth or None) for the cameras a guide frame was
    given for; ``stage_ms`` the stages' times (cameras side by side: the slowest camera's time of each)."""

    key: tuple
    counts: dict[str, int]
    flags: list[str]
    sparse: dict[str, np.ndarray]
    masks_small: dict[str, np.ndarray]
    mask_a: np.ndarray | None
    plane: GroundPlane | None
    completed: dict[str, tuple[np.ndarray, np.ndarray | None]]
    stage_ms: dict[str, float]


def products_key(scan: Scan | None, enabled: Mapping[str, bool]) -> tuple:
    """What a scan's products depend on besides the rig: the scan itself and the stages switched on."""
    return (
        None if scan is None else (scan.seq, scan.capture_ns, id(scan)),
        enabled["occluder"],
        enabled["pierce"],
        enabled["ground"],
    )


def _mask_a(ctx: ScanContext, runner: StageRunner, occ_pts: np.ndarray, flags: list[str]):
    """(camera A's full-size occluder mask, read-only as it is kept for the scan, or None; ms)."""
    ms: dict[str, float] = {}
    with timed(ms, "occluder"):
        rig = ctx.rig
        mask_a = runner.one(
            "occluder",
            flags,
            occluder_mask,
            occ_pts,
            rig.camera(ctx.camera_a),
            config=ctx.occluder,
            boxes=rig.occluders,
        )
        if mask_a is not None:  # kept for the scan: read-only, so its geometry is cached by identity
            mask_a.setflags(write=False)
    return mask_a, ms["occluder"]


class _ScanInputs(NamedTuple):
    """What every camera's share of the scan work reads: the scan's points (lidar frame) and times, the occluder's
    points (mask over the points, and the points in the rig frame), the occluder boxes the lidar sees enough of,
    the ground plane, the scan, the trajectory."""

    pts_lidar: np.ndarray
    times: np.ndarray
    occ: np.ndarray | None
    occ_pts: np.ndarray
    present: dict
    plane: GroundPlane | None
    scan: Scan | None
    traj: object | None


def _camera_work(ctx, runner, enabled, flags, inp: _ScanInputs, name, image, frame_ns):
    """One camera's share: projection (with ``frame_ns``, of the points moved to that time along ``traj``),
    pierce-through removal, ground seeds, occluder mask at depth resolution, and with ``image`` the completion.
    Returns (sparse depth or None, mask or None, counts, ms per stage, points removed, (small, dense) or None)."""
    rig, dcam = ctx.rig, ctx.depth_cams[name]
    pts_lidar, times, occ, occ_pts, present, plane, cur, traj = inp
    counts: dict[str, int] = {}
    ms = {"project": 0.0, "pierce": 0.0, "ground": 0.0, "occluder": 0.0}
    removed = 0
    use, tt, fixed = pts_lidar, times, occ
    if occ is not None and name == ctx.camera_a:
        use, tt, fixed = pts_lidar[~occ], times[~occ], None  # depth of what lies behind the occluder
    with timed(ms, "project"):
        if frame_ns is not None and traj is not None and use.shape[0]:
            moved = runner.one(
                "motion", flags, points_at_time, use, tt, traj, ctx.lidar.rig_from_lidar, frame_ns, fixed
            )
            if moved is not None:
                use = moved.astype(np.float32)
                counts[f"{name}_motion_compensated"] = 1
        proj = runner.one("project", flags, project_scan, use, dcam, ctx.camera_from_lidar[name], tt)
    if proj is None:
        return None, None, counts, ms, 0, None
    counts[f"{name}_projected"] = proj.n_pixels
    counts[f"{name}_behind"] = proj.n_behind
    if proj.no_overlap and cur is not None and pts_lidar.shape[0]:
        flags.append(f"no_lidar_overlap: {name}")
    sparse = proj.depth
    with timed(ms, "pierce"):
        if enabled["pierce"]:
            pr = runner.one("pierce", flags, remove_pierce_through, sparse, ctx.pierce[name])
            if pr is not None:
                sparse = pr.depth
                removed += pr.n_removed
        if enabled["pierce"] and occ is not None and name != ctx.camera_a:
            if present:  # points behind the occluder as this camera sees it (the lidar may barely see it)
                pb = runner.one("pierce", flags, remove_behind_boxes, sparse, dcam, present)
                if pb is not None:
                    sparse = pb.depth
                    removed += pb.n_removed
    if plane is not None:
        with timed(ms, "ground"):
            if sparse is proj.depth:
                sparse = sparse.copy()
            grid = normalised_grid(rig.camera(name), dcam.height, dcam.width)
            seeds = runner.one("ground", flags, seed_ground, sparse, dcam, grid, plane)
            counts[f"{name}_ground_seeds"] = int(seeds or 0)
    mask = None
    if occ_pts.shape[0]:
        with timed(ms, "occluder"):
            mask = runner.one(
                "occluder",
                flags,
                occluder_mask,
                occ_pts,
                rig.camera(name),
                dcam.height,
                dcam.width,
                ctx.occluder,
                rig.occluders,
            )
    completed = None
    if image is not None:
        with timed(ms, "complete"):
            ignore = mask if name == ctx.camera_a else None
            # (threaded: each camera's completion stays in one thread, the cameras' jobs are the parallel part)
            completed = runner.one("complete", flags, ctx.complete, name, image, sparse, ignore, True)
    return sparse, mask, counts, ms, removed, completed


def scan_products(
    ctx: ScanContext,
    scan: Scan | None,
    runner: StageRunner,
    enabled: Mapping[str, bool],
    trajectory=None,
    guides: Mapping[str, np.ndarray] | None = None,
    frame_times: Mapping[str, int] | None = None,
) -> ScanProducts:
    """The products of ``scan`` (None: no scan, everything empty and flagged ``no_scan``). ``enabled``: the
    stages switched on (``occluder``, ``pierce``, ``ground``); ``trajectory`` (the rig's motion, or None for a
    standing rig) with ``frame_times`` (camera -> capture ns of its frame): each camera's points are moved to its
    frame's time; ``guides`` camera -> the frame each camera's depth is completed with now (None: not
    completed). A stage that fails is counted in ``runner.errors`` and flagged; the rest goes on."""
    rig, flags, counts = ctx.rig, [], {}
    stage_ms: dict[str, float] = {}
    if scan is None:
        flags.append("no_scan")
        pts_lidar = np.zeros((0, 3), np.float32)
        times = np.zeros(0, np.int64)
    else:
        pts_lidar, times = scan.points, scan.time_ns
    counts["scan_points"] = int(pts_lidar.shape[0])
    if pts_lidar.shape[0] == 0 and scan is not None:
        flags.append("empty_scan")
    with timed(stage_ms, "occluder"):
        use_boxes = enabled["occluder"] and bool(rig.occluders)
        pts_all, finite, occ_all = lidar_points_in_rig(
            pts_lidar,
            ctx.lidar.rig_from_lidar,
            rig.occluders if use_boxes else None,
            ctx.occluder.point_margin_m,
        )
        if not finite.all():
            counts["scan_nonfinite"] = int((~finite).sum())
        occ = occ_all if use_boxes else None
        counts["occluder_points"] = 0 if occ is None else int(occ.sum())
        occ_pts = pts_all[occ] if occ is not None else np.zeros((0, 3))
    plane = None
    with timed(stage_ms, "ground"):
        if enabled["ground"] and scan is not None:
            # the finite points outside the occluder (pts_all is NaN where a point is not finite)
            plane = runner.one(
                "ground", flags, fit_ground_plane, pts_all, select=None if occ is None else ~occ
            )
            if plane is None and pts_lidar.shape[0]:
                flags.append("no_ground_plane")

    guides = guides or {}
    at = frame_times if trajectory is not None and scan is not None and frame_times else {}
    present = {}
    if enabled["pierce"] and occ is not None:  # the boxes the lidar sees enough of, for the other cameras
        with timed(stage_ms, "pierce"):
            margin, least = ctx.occluder.point_margin_m, ctx.occluder.min_points
            present = {
                k: b
                for k, b in rig.occluders.items()
                if int(points_in_occluders(occ_pts, [b], margin).sum()) >= least
            }
    inp = _ScanInputs(pts_lidar, times, occ, occ_pts, present, plane, scan, trajectory)
    jobs = {
        name: (_camera_work, (ctx, runner, enabled, flags, inp, name, guides.get(name), at.get(name)))
        for name in rig.cameras
    }
    if counts["occluder_points"]:
        jobs[None] = (_mask_a, (ctx, runner, occ_pts, flags))
    done = runner.many("scan", flags, jobs)
    mask_a, ms_a = done.pop(None, (None, 0.0))
    stage_ms["occluder"] += ms_a
    parallel = runner.threads > 1 and len(jobs) > 1
    sparse_by_cam, masks_small, completed = {}, {}, {}
    removed_total = 0
    per_stage: dict[str, list[float]] = {}
    for name in rig.cameras:
        if name not in done:
            continue
        sparse, mask, cam_counts, ms, removed, made = done[name]
        counts.update(cam_counts)
        if made is not None:
            completed[name] = made
        removed_total += removed
        for stage, v in ms.items():
            per_stage.setdefault(stage, []).append(v)
        if sparse is not None:
            sparse_by_cam[name] = sparse
        if mask is not None:
            masks_small[name] = mask
    for stage, v in per_stage.items():  # cameras side by side: the slowest camera's time of each stage
        stage_ms[stage] = stage_ms.get(stage, 0.0) + (max(v) if parallel else sum(v))
    counts["pierce_removed"] = removed_total
    return ScanProducts(
        key=products_key(scan, enabled),
        counts=counts,
        flags=flags,
        sparse=sparse_by_cam,
        masks_small=masks_small,
        mask_a=mask_a,
        plane=plane,
        completed=completed,
        stage_ms=stage_ms,
    )


def frame_depths(
    ctx: ScanContext,
    runner: StageRunner,
    products: ScanProducts,
    images: Mapping[str, np.ndarray],
    kept: dict[str, tuple[tuple, np.ndarray]],
    fresh: Mapping[str, np.ndarray],
    per_frame: bool,
    flags: list[str],
) -> tuple[dict[str, np.ndarray], dict[str, np.ndarray]]:
    """(camera -> dense depth, camera -> frame at depth resolution) for this frame's ``images``: the depth kept
    for the products (``kept``: camera -> (products' key, dense), updated here), else (``per_frame``, or a camera
    the products were not completed for) completed now, guided by this frame. ``fresh``: frames at depth
    resolution the products' completion made just now. Camera A's frame at depth resolution is left to the
    caller when it has an occluder (its source for the novel views is its refilled frame)."""
    key = products.key
    depths: dict[str, np.ndarray] = {}
    smalls: dict[str, np.ndarray] = {}
    jobs = {}
    for name, img in images.items():
        sparse = products.sparse.get(name)
        if sparse is None:
            continue
        have = kept.get(name)
        if not per_frame and have is not None and have[0] == key:
            depths[name] = have[1]
            if name in fresh:
                smalls[name] = fresh[name]
            elif not (name == ctx.camera_a and products.mask_a is not None):
                jobs[name] = (ctx.small, (name, img))
            continue
        ignore = products.masks_small.get(name) if name == ctx.camera_a else None
        jobs[name] = (ctx.complete, (name, img, sparse, ignore, runner.threads > 1))
    for name, res in runner.many("complete", flags, jobs).items():
        if isinstance(res, tuple):
            smalls[name], dense = res
            if dense is not None:
                depths[name] = dense
                kept[name] = (key, dense)
        else:
            smalls[name] = res
    for name in list(kept):
        if name not in products.sparse:
            del kept[name]
    return depths, smalls


def warm_up_inputs(rig: Rig, lidar, beams: int, columns: int) -> tuple[dict[str, Frame], list[Scan]]:
    """Synthetic frames of each camera's size and two scans of ``beams`` x ``columns`` rays (a sphere of 8 m,
    with some points on each occluder box), to run every stage once before a stream starts (numba compiles or
    loads its kernels on the first call)."""
    bb, cc = np.mgrid[0:beams, 0:columns]
    az = np.pi - 2 * np.pi * (cc + 0.5) / columns
    lo, hi = lidar.vertical_fov_deg or (-16.0, 16.0)
    el = np.radians(np.linspace(hi, lo, beams))[:, None] * np.ones((1, columns))
    dirs = np.stack([np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)], -1).reshape(-1, 3)
    pts = dirs * 8.0
    lidar_from_rig = invert(lidar.rig_from_lidar)
    for i, box in enumerate(rig.occluders.values()):
        g = np.linspace(-0.4, 0.4, 8)
        local = np.stack(np.meshgrid(g, g, g), -1).reshape(-1, 3) * np.asarray(box.size_m)
        on_box = transform_points(lidar_from_rig @ box.rig_from_box, local)
        pts[i * on_box.shape[0] : (i + 1) * on_box.shape[0]] = on_box
    pts = pts.astype(np.float32)
    frames = {
        n: Frame(np.full((s.model.height, s.model.width, 3), 100, np.uint8), n, 0, 0)
        for n, s in rig.cameras.items()
    }
    scans = [Scan(pts, lidar.name, k, k, beam=bb.ravel(), column=cc.ravel()) for k in range(2)]
    return frames, scans
