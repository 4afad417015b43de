"""Targetless calibration with pycolmap (SIFT features, exhaustive matching, incremental mapping) on ordinary
scene images, scaled by one known distance, optionally held to a rig structure afterwards; and a textured scene
to render the dolly views from.

COLMAP's pixel convention puts (0, 0) at the top-left corner of the top-left pixel; ours (OpenCV's) at its centre,
so principal points differ by 0.5 px: converted here. COLMAP's ``OPENCV`` camera model is our ``pinhole4``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.geometry import CameraModel, as_transform, invert

__all__ = [
    "TexturedPlane",
    "textured_scene",
    "camera_rays",
    "render",
    "render_dolly",
    "TargetlessResult",
    "calibrate_targetless",
]


@dataclass(frozen=True, eq=False)
class TexturedPlane:
    """A rectangle ``size_m`` (width along its x, height along its y) centred at the origin of ``world_from_plane``
    (its z is the normal), painted with ``texture`` (H, W) uint8 stretched over it."""

    world_from_plane: np.ndarray
    size_m: tuple[float, float]
    texture: np.ndarray


def _texture(rng: np.random.Generator, shape: tuple[int, int]) -> np.ndarray:
    """Multi-scale blob noise: plenty of SIFT features at every scale."""
    import cv2

    h, w = shape
    acc = np.zeros((h, w), np.float32)
    for scale, amp in ((64, 1.0), (16, 0.7), (4, 0.5), (1.5, 0.35)):
        small = rng.normal(size=(max(2, int(h / scale)), max(2, int(w / scale)))).astype(np.float32)
        acc += amp * cv2.resize(small, (w, h), interpolation=cv2.INTER_CUBIC)
    acc = (acc - acc.mean()) / (acc.std() + 1e-9)
    return np.clip(128 + 45 * acc, 0, 255).astype(np.uint8)


def textured_scene(seed: int = 0, centre_x_m: float = 0.2, centre_z_m: float = -0.15) -> list[TexturedPlane]:
    """A wall 4 m ahead (+y), a floor, and three panels at 1.8-2.8 m for parallax (world z up)."""
    rng = np.random.default_rng(seed)
    facing = np.array([[1.0, 0, 0], [0, 0, 1.0], [0, -1.0, 0]])  # plane x -> world x, plane y -> world -z
    planes = [
        TexturedPlane(
            as_transform(facing, [centre_x_m, 4.0, centre_z_m]), (9.0, 6.0), _texture(rng, (1200, 1800))
        ),
        TexturedPlane(
            as_transform(np.eye(3), [centre_x_m, 2.5, -1.4]), (9.0, 5.0), _texture(rng, (1000, 1800))
        ),
    ]
    for dx, dy, dz, w, h in (
        (-0.6, 1.8, 0.2, 0.6, 0.8),
        (0.9, 2.3, -0.5, 0.8, 0.6),
        (0.1, 2.8, 0.5, 0.7, 0.5),
    ):
        planes.append(
            TexturedPlane(
                as_transform(facing, [centre_x_m + dx, dy, centre_z_m + dz]),
                (w, h),
                _texture(rng, (int(h * 400), int(w * 400))),
            )
        )
    return planes


def camera_rays(camera: CameraModel) -> np.ndarray:
    """(H*W, 3) unit ray directions of every pixel in the camera frame (depends on the intrinsics only)."""
    return camera.with_pose(np.eye(4)).rays()[1]


def render(
    camera: CameraModel, planes: list[TexturedPlane], background: int = 90, rays_in_camera=None
) -> np.ndarray:
    """(H, W) uint8 image of the planes seen by ``camera`` (its lens distortion included), nearest plane wins.
    ``rays_in_camera`` (from :func:`camera_rays`) saves undistorting the pixel grid again for the same lens."""
    import cv2

    if rays_in_camera is None:
        rays_in_camera = camera_rays(camera)
    dirs = rays_in_camera @ camera.world_from_camera[:3, :3].T
    o = camera.centre_in_world
    best_t = np.full(len(dirs), np.inf)
    out = np.full(len(dirs), float(background), np.float32)
    for pl in planes:
        plane_from_world = invert(pl.world_from_plane)
        d = dirs @ plane_from_world[:3, :3].T
        oo = plane_from_world[:3, :3] @ o + plane_from_world[:3, 3]
        with np.errstate(divide="ignore", invalid="ignore"):
            t = -oo[2] / d[:, 2]
        # the ray's point on the plane, in the plane's frame: one contiguous array per coordinate
        px = oo[0] + t * d[:, 0]
        py = oo[1] + t * d[:, 1]
        w, h = pl.size_m
        hit = (t > 0) & (t < best_t) & (np.abs(px) <= w / 2) & (np.abs(py) <= h / 2)
        if not np.any(hit):
            continue
        th, tw = pl.texture.shape
        # texture coordinates in the pixel-centre convention
        u = ((px[hit] / w) + 0.5) * tw - 0.5
        v = ((py[hit] / h) + 0.5) * th - 0.5
        n = int(hit.sum())
        cols = 4096  # remap takes maps under 32767 on a side: fold the hits into rows
        rows = -(-n // cols)
        mu = np.zeros(rows * cols, np.float32)
        mv = np.zeros(rows * cols, np.float32)
        mu[:n], mv[:n] = u, v
        vals = cv2.remap(pl.texture, mu.reshape(rows, cols), mv.reshape(rows, cols), cv2.INTER_LINEAR)
        out[hit] = vals.ravel()[:n]
        best_t[hit] = t[hit]
    return np.clip(out, 0, 255).astype(np.uint8).reshape(camera.height, camera.width)


def render_dolly(
    data, out_dir: Path, scene: list[TexturedPlane] | None = None, blur_px: float = 0.0
) -> list[Path]:
    """Render every view of a simulated dolly (``simulate.DollyData``) as ``cam{r}@pos{p}.png`` into ``out_dir``."""
    import cv2

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    scene = textured_scene() if scene is None else scene
    rays = {c: camera_rays(cam) for c, cam in enumerate(data.cameras)}
    paths = []
    for (c, p), pose in sorted(data.world_from_camera.items()):
        img = render(data.cameras[c].with_pose(pose), scene, rays_in_camera=rays[c])
        if blur_px > 0:
            img = cv2.GaussianBlur(img, (0, 0), blur_px)
        path = out / f"cam{c}@pos{p}.png"
        cv2.imwrite(str(path), img)
        paths.append(path)
    return paths


@dataclass
class TargetlessResult:
    """Cameras (``world_from_camera`` in the reconstruction's frame, metres after scaling) keyed by image stem,
    the images that could not be registered, the scale applied, the reconstruction's reprojection error and the
    wall time of each stage (s) with its CPU time over all threads (``cpu_s``: what load does not change). With a rig grid, ``cameras`` are the rig-constrained ones and ``sfm_cameras`` what
    SfM gave before (else the same), with ``rig_rms_px`` the rig-constrained solve's RMS reprojection error."""

    cameras: dict[str, CameraModel]
    unregistered: list[str]
    scale: float
    mean_reprojection_error_px: float
    timing_s: dict = field(default_factory=dict)
    cpu_s: dict = field(default_factory=dict)
    sfm_cameras: dict[str, CameraModel] = field(default_factory=dict)
    rig_rms_px: float | None = None


def _tracks_from_reconstruction(rec, stems: list[str], scale: float):
    """Feature tracks of a pycolmap reconstruction for the views ``stems`` (in that order): (Tracks, points (N, 3)
    in metres). COLMAP's pixel (0, 0) is the top-left pixel's corner: shifted into our convention."""
    from .track_bundle import Tracks

    index = {}
    for image_id, img in rec.images.items():
        stem = Path(img.name).stem
        if img.has_pose and stem in stems:
            index[image_id] = (stems.index(stem), np.array([p.xy for p in img.points2D]) - 0.5)
    view, point, pixels, xyz = [], [], [], []
    for n, p3d in enumerate(rec.points3D.values()):
        xyz.append(p3d.xyz)
        for el in p3d.track.elements:
            if el.image_id in index:
                v, px = index[el.image_id]
                view.append(v)
                point.append(n)
                pixels.append(px[el.point2D_idx])
    return Tracks(np.array(view), np.array(point), np.array(pixels)), np.array(xyz) * scale


def _opencv_features(db, image_dir, names, mode, reader, max_image_size: int, max_features: int) -> None:
    """SIFT keypoints and descriptors from OpenCV into a new COLMAP database: keypoints as COLMAP's (x, y, affine
    shape) with (0, 0) at the top-left pixel's corner, descriptors as RootSIFT bytes (COLMAP's L1_ROOT
    normalisation, times 512, clipped to 255)."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    import cv2
    import pycolmap

    pycolmap.Database.open(db).close()
    pycolmap.import_images(db, image_dir, mode, names, reader)

    def detect(name):
        gray = cv2.imread(str(image_dir / name), cv2.IMREAD_GRAYSCALE)
        if gray is None:
            raise ValueError(f"{image_dir / name}: cannot read image")
        factor = min(1.0, max_image_size / max(gray.shape))
        small = (
            gray
            if factor == 1.0
            else cv2.resize(gray, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
        )
        kps, desc = cv2.SIFT_create(nfeatures=max_features).detectAndCompute(small, None)
        if desc is None:
            return np.zeros((0, 6), np.float32), np.zeros((0, 128), np.uint8)
        # pixel centres scale about -0.5: back to full resolution, then to COLMAP's corner convention
        xy = (np.array([k.pt for k in kps]) + 0.5) / factor
        scale = np.array([k.size for k in kps]) / (2 * factor)
        angle = np.radians([k.angle for k in kps])
        c, s = scale * np.cos(angle), scale * np.sin(angle)
        keypoints = np.column_stack([xy, c, -s, s, c]).astype(np.float32)
        root = np.sqrt(desc / np.maximum(desc.sum(axis=1, keepdims=True), 1e-12))
        return keypoints, np.clip(np.round(512 * root), 0, 255).astype(np.uint8)

    database = pycolmap.Database.open(db)
    try:
        images = database.read_all_images()
        with ThreadPoolExecutor(max_workers=os.cpu_count() or 1) as pool:
            results = list(pool.map(detect, [im.name for im in images]))
        for im, (keypoints, descriptors) in zip(images, results, strict=True):
            database.write_keypoints(im.image_id, keypoints)
            database.write_descriptors(
                im.image_id, pycolmap.FeatureDescriptors(pycolmap.FeatureExtractorType.SIFT, descriptors)
            )
    finally:
        database.close()


def calibrate_targetless(
    image_paths: list[Path],
    work_dir: Path,
    known_distance: tuple[str, str, float] | None = None,
    per_image_cameras: bool = True,
    max_image_size: int = 1600,
    max_features: int = 4000,
    grid: dict[str, tuple[int, int]] | None = None,
    rig_model: str = "pinhole5",
    fast_mapping: bool = True,
    features: str = "opencv",
) -> TargetlessResult:
    """Structure from motion on ordinary scene images. ``known_distance`` = (stem_a, stem_b, metres) between two
    camera centres fixes the scale; ``per_image_cameras`` gives every image its own intrinsics (the thesis's
    treatment of the 15 dolly views), else all images share one camera.

    ``grid`` (stem -> (physical camera, rig position)) is the rig constraint: after mapping, a bundle adjustment
    of the feature tracks (:func:`track_bundle.bundle_adjust_tracks`, lens model ``rig_model``) holds one set of
    intrinsics per physical camera and one relative pose per camera down the positions, with the known distance
    for scale. ``features``: ``"opencv"`` detects SIFT with OpenCV (about 3x faster on the CPU than COLMAP's own,
    one image per thread) and writes it into COLMAP's database in COLMAP's form (RootSIFT bytes, pixel corner
    convention); ``"colmap"`` runs COLMAP's extractor. ``fast_mapping`` runs COLMAP's global bundle adjustments less often (when the model has grown by
    half, not by a tenth), refines each once and leaves redundant points out of them (COLMAP's defaults
    otherwise): about 40 % less mapping CPU time on the dolly with the same accuracy
    (``benchmarks/results/calib_targetless.json``)."""
    import time

    import pycolmap

    paths = [Path(p) for p in image_paths]
    if len(paths) < 3:
        raise ValueError(f"targetless calibration needs at least 3 images, got {len(paths)}")
    folders = {p.parent.resolve() for p in paths}
    if len(folders) != 1:
        raise ValueError("targetless calibration: all images must be in one folder")
    if grid is not None:
        missing = sorted(p.stem for p in paths if p.stem not in grid)
        if missing:
            raise ValueError(f"targetless calibration: the rig grid does not place {missing[:5]}")
        if known_distance is None:
            raise ValueError("targetless calibration with a rig grid needs a known distance for scale")
    image_dir = folders.pop()
    work = Path(work_dir)
    work.mkdir(parents=True, exist_ok=True)
    db = work / "database.db"
    if db.exists():
        db.unlink()
    timing: dict[str, float] = {}
    cpu: dict[str, float] = {}
    t0, c0 = time.perf_counter(), time.process_time()
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    extraction = pycolmap.FeatureExtractionOptions()
    extraction.max_image_size = max_image_size
    extraction.use_gpu = False
    extraction.sift.max_num_features = max_features
    mode = pycolmap.CameraMode.PER_IMAGE if per_image_cameras else pycolmap.CameraMode.SINGLE
    if features == "opencv":
        _opencv_features(db, image_dir, [p.name for p in paths], mode, reader, max_image_size, max_features)
    elif features == "colmap":
        pycolmap.extract_features(
            db,
            image_dir,
            image_names=[p.name for p in paths],
            camera_mode=mode,
            reader_options=reader,
            extraction_options=extraction,
            device=pycolmap.Device.cpu,
        )
    else:
        raise ValueError(f"targetless calibration: features must be 'opencv' or 'colmap', got {features!r}")
    timing["features"], cpu["features"] = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    pycolmap.match_exhaustive(db, device=pycolmap.Device.cpu)
    timing["matching"], cpu["matching"] = time.perf_counter() - t0, time.process_time() - c0
    t0, c0 = time.perf_counter(), time.process_time()
    opts = pycolmap.IncrementalPipelineOptions()
    opts.ba_refine_focal_length = True
    opts.ba_refine_principal_point = True
    opts.ba_refine_extra_params = True
    opts.multiple_models = False
    if fast_mapping:
        opts.ba_global_frames_ratio = 1.5
        opts.ba_global_points_ratio = 1.5
        opts.ba_global_max_refinements = 1
        opts.ba_local_max_refinements = 1
        opts.mapper.ba_global_ignore_redundant_points3D = True
    models = pycolmap.incremental_mapping(db, image_dir, work / "sparse", options=opts)
    timing["mapping"], cpu["mapping"] = time.perf_counter() - t0, time.process_time() - c0
    if not models:
        raise ValueError("targetless calibration: COLMAP could not reconstruct the images (too few matches?)")
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    cams: dict[str, CameraModel] = {}
    for img in rec.images.values():
        if not img.has_pose:
            continue
        cam = rec.cameras[img.camera_id]
        fx, fy, cx, cy, k1, k2, p1, p2 = cam.params
        k = np.array([[fx, 0, cx - 0.5], [0, fy, cy - 0.5], [0, 0, 1.0]])
        cam_from_world = np.eye(4)
        cam_from_world[:3, :4] = img.cam_from_world().matrix()
        stem = Path(img.name).stem
        cams[stem] = CameraModel(
            stem, cam.width, cam.height, k, np.array([k1, k2, p1, p2, 0.0]), invert(cam_from_world)
        )
    scale = 1.0
    if known_distance is not None:
        a, b, dist_m = known_distance
        if a not in cams or b not in cams:
            raise ValueError(
                f"targetless calibration: {a!r} or {b!r} (the known distance's images) was not registered"
            )
        d = np.linalg.norm(cams[a].centre_in_world - cams[b].centre_in_world)
        scale = dist_m / d
        for n, c in cams.items():
            t = c.world_from_camera.copy()
            t[:3, 3] *= scale
            cams[n] = c.with_pose(t)
    missing = sorted(p.stem for p in paths if p.stem not in cams)
    err = (
        float(rec.compute_mean_reprojection_error())
        if hasattr(rec, "compute_mean_reprojection_error")
        else float("nan")
    )
    result = TargetlessResult(cams, missing, float(scale), err, timing, cpu, dict(cams))
    if grid is not None:
        from .track_bundle import bundle_adjust_tracks

        t0, c0 = time.perf_counter(), time.process_time()
        stems = sorted(cams)
        tracks, points = _tracks_from_reconstruction(rec, stems, scale)
        a, b, dist_m = known_distance
        held = bundle_adjust_tracks(
            tracks,
            np.array([grid[s][0] for s in stems]),
            np.array([grid[s][1] for s in stems]),
            [cams[s] for s in stems],
            points,
            rig=True,
            known_distance=(stems.index(a), stems.index(b), dist_m),
            model=rig_model,
        )
        result.cameras = {s: c for s, c in zip(stems, held.cameras, strict=True)}
        result.rig_rms_px = held.rms_px
        timing["rig_bundle"], cpu["rig_bundle"] = time.perf_counter() - t0, time.process_time() - c0
    return result
