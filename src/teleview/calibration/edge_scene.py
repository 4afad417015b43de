"""A synthetic street for the targetless camera-lidar refinement: boxes standing on a ground plane in front of a far
wall, seen by a KITTI-like camera and a 64-ring spinning lidar, with the exact ``camera_from_lidar``.

Frames: lidar x forward, y left, z up (metres); the camera follows the project convention. The lidar's points are
in KITTI's Velodyne order: ring by ring from the top laser down, each ring a counter-clockwise sweep that starts
near azimuth 0 (straight ahead) at a random phase, so that ring boundaries fall in the camera's view as they do on
KITTI. Optional beam width: each lidar return is the nearest of three rays across the beam (the centre and
``beam_halfwidth_rad`` either side in azimuth), which widens near silhouettes as a real beam's divergence does.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleview.geometry import CAMERA_FROM_LIDAR_AXES, CameraModel, as_transform, invert, rotation_from_rvec

from .lidar_camera import EdgeFrame

__all__ = ["EdgeScene", "edge_scene", "render_edge_frame", "KITTI_LIKE_CAMERA_FROM_LIDAR"]

# a KITTI-like mounting: the lidar 27 cm behind and 8 cm above the camera, rotated by a few tenths of a degree
KITTI_LIKE_CAMERA_FROM_LIDAR = (
    as_transform(rotation_from_rvec(np.radians([0.3, -0.2, 0.4])), [0.02, -0.08, -0.27])
    @ CAMERA_FROM_LIDAR_AXES
)
LIDAR_HEIGHT_M = 1.73
WALL_X_M = 45.0


@dataclass(frozen=True)
class EdgeScene:
    """Axis-aligned boxes in the lidar frame, (B, 2, 3) min and max corners in metres, each with an albedo
    (B,) in [0, 1]."""

    boxes: np.ndarray
    albedo: np.ndarray


def edge_scene(seed: int = 0, n_boxes: int = 14) -> EdgeScene:
    """A random street: ``n_boxes`` boxes 5-30 m ahead inside a camera's 80 degree view, standing on the ground."""
    rng = np.random.default_rng(seed)
    x = rng.uniform(5.0, 30.0, n_boxes)
    y = rng.uniform(-0.7, 0.7, n_boxes) * x
    size = np.column_stack(
        [rng.uniform(0.4, 2.5, n_boxes), rng.uniform(0.4, 2.5, n_boxes), rng.uniform(0.8, 3.0, n_boxes)]
    )
    lo = np.column_stack([x, y - size[:, 1] / 2, np.full(n_boxes, -LIDAR_HEIGHT_M)])
    boxes = np.stack([lo, lo + size], axis=1)
    return EdgeScene(boxes, rng.uniform(0.15, 0.9, n_boxes))


def _cast(scene: EdgeScene, origin: np.ndarray, dirs: np.ndarray, chunk: int = 32768):
    """Nearest hit along each ray: (distance (N,), what (N,): box index, -1 ground, -2 wall, -3 nothing, normal
    axis (N,) of the box face hit: 0 x, 1 y, 2 z)."""
    n = len(dirs)
    dist = np.full(n, np.inf)
    what = np.full(n, -3, dtype=np.int64)
    axis = np.zeros(n, dtype=np.int64)
    with np.errstate(divide="ignore", invalid="ignore"):
        t_ground = np.where(dirs[:, 2] < 0, (-LIDAR_HEIGHT_M - origin[2]) / dirs[:, 2], np.inf)
        t_wall = np.where(dirs[:, 0] > 0, (WALL_X_M - origin[0]) / dirs[:, 0], np.inf)
        for t_hit, code in ((t_ground, -1), (t_wall, -2)):
            better = t_hit < dist
            dist[better], what[better] = t_hit[better], code
        inv = 1.0 / dirs
        lo, hi = scene.boxes[:, 0] - origin, scene.boxes[:, 1] - origin
        for s in range(0, n, chunk):
            # slab test per axis on (rays, boxes) arrays: the reductions over the three axes as elementwise
            # maxima and minima (the same values; on ties the first axis, as argmax takes it)
            tmin, tmax = [], []
            for k in range(3):
                iv = inv[s : s + chunk, k, None]
                t1, t2 = lo[None, :, k] * iv, hi[None, :, k] * iv
                tmin.append(np.minimum(t1, t2))
                tmax.append(np.maximum(t1, t2))
            t_near = np.maximum(np.maximum(tmin[0], tmin[1]), tmin[2])
            near_axis = np.where(
                (tmin[0] >= tmin[1]) & (tmin[0] >= tmin[2]), 0, np.where(tmin[1] >= tmin[2], 1, 2)
            )
            t_far = np.minimum(np.minimum(tmax[0], tmax[1]), tmax[2])
            hit = (t_near <= t_far) & (t_near > 0)
            t_box = np.where(hit, t_near, np.inf)
            b = np.argmin(t_box, axis=1)
            tb = t_box[np.arange(len(b)), b]
            better = tb < dist[s : s + chunk]
            idx = np.nonzero(better)[0] + s
            dist[idx], what[idx] = tb[better], b[better]
            axis[idx] = near_axis[np.arange(len(b)), b][better]
    return dist, what, axis


def _scan(scene, rng, beam_halfwidth_rad, range_noise_m, az_step_deg=0.18):
    """(N, 4) lidar points x y z reflectance in KITTI's Velodyne order."""
    elevations = np.radians(np.linspace(2.0, -24.8, 64))
    step = np.radians(az_step_deg)
    # a ring runs 0 .. pi, then -pi .. 0: counter-clockwise from straight ahead, at a random phase
    az = np.angle(np.exp(1j * (np.arange(int(round(360 / az_step_deg))) * step + rng.uniform(0, step))))
    el, a = np.meshgrid(elevations, az, indexing="ij")
    el, a = el.ravel(), a.ravel()
    best = np.full(len(a), np.inf)
    for offset in (0.0, -beam_halfwidth_rad, beam_halfwidth_rad) if beam_halfwidth_rad > 0 else (0.0,):
        d = np.column_stack([np.cos(el) * np.cos(a + offset), np.cos(el) * np.sin(a + offset), np.sin(el)])
        best = np.minimum(best, _cast(scene, np.zeros(3), d)[0])
    ok = np.isfinite(best) & (best < 80.0)
    r = best[ok] + rng.normal(0.0, range_noise_m, int(ok.sum()))
    d = np.column_stack([np.cos(el) * np.cos(a), np.cos(el) * np.sin(a), np.sin(el)])[ok]
    return np.column_stack([d * r[:, None], np.full(len(r), 0.5)])


def _image(
    scene, camera: CameraModel, camera_from_lidar, rng, noise_grey: float, blur_px: float
) -> np.ndarray:
    """The camera's (H, W, 3) uint8 view: boxes shaded by albedo and face, a textured ground, a striped wall."""
    import cv2

    lidar_from_camera = invert(camera_from_lidar)
    _, dirs_c = camera.with_pose(np.eye(4)).rays()  # every pixel centre, row-major, in the camera frame
    origin = lidar_from_camera[:3, 3]
    dirs = dirs_c @ lidar_from_camera[:3, :3].T
    dist, what, axis = _cast(scene, origin, dirs)
    p = origin + dirs * np.where(np.isfinite(dist), dist, 0.0)[:, None]
    grey = np.full(len(dirs), 0.55)  # sky
    ground = what == -1
    grey[ground] = 0.35 + 0.04 * np.sin(p[ground, 0] * 2.1) * np.sin(p[ground, 1] * 1.7)
    wall = what == -2
    grey[wall] = 0.6 + 0.15 * (np.floor(p[wall, 1] / 3.0) % 2)
    box = what >= 0
    face = np.array([1.0, 0.75, 1.15])[axis[box]]
    grey[box] = np.clip(scene.albedo[what[box]] * face, 0.0, 1.0)
    img = (grey.reshape(camera.height, camera.width) * 255.0).astype(np.float32)
    if blur_px > 0:
        img = cv2.GaussianBlur(img, (0, 0), blur_px)
    img += rng.normal(0.0, noise_grey, img.shape).astype(np.float32)
    g = np.clip(np.round(img), 0, 255).astype(np.uint8)
    return np.repeat(g[:, :, None], 3, axis=2)


def kitti_like_camera() -> CameraModel:
    """A 1242x375 pinhole camera with KITTI's focal length (707 px)."""
    return CameraModel(
        "cam", 1242, 375, np.array([[707.0, 0.0, 621.0], [0.0, 707.0, 187.5], [0.0, 0.0, 1.0]])
    )


def render_edge_frame(
    scene: EdgeScene,
    seed: int = 0,
    camera: CameraModel | None = None,
    camera_from_lidar: np.ndarray = KITTI_LIKE_CAMERA_FROM_LIDAR,
    beam_halfwidth_rad: float = 0.0,
    range_noise_m: float = 0.02,
    noise_grey: float = 2.0,
    blur_px: float = 0.7,
) -> EdgeFrame:
    """One camera image and one lidar scan (points (N, 4): x y z reflectance) of ``scene``; ``seed`` draws the
    lidar's azimuth phase and both sensors' noise, so that seeds give independent captures of the same scene."""
    rng = np.random.default_rng(seed)
    cam = camera if camera is not None else kitti_like_camera()
    return EdgeFrame(
        cam,
        _image(scene, cam, camera_from_lidar, rng, noise_grey, blur_px),
        _scan(scene, rng, beam_halfwidth_rad, range_noise_m),
    )
