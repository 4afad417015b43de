"""Projection of a lidar scan into a camera: a z-buffered sparse depth image that keeps per-point time and index.

Frames: points in the lidar frame (x forward, y left, z up), ``camera_from_lidar`` 4x4 float64; the depth image is
(H, W) float32 metres along the camera z axis, 0 = no point. A point lands on the pixel whose centre is nearest
(pixel (0, 0) is the centre of the top-left pixel); where several points land on one pixel the nearest wins.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from teleview.geometry import CameraModel

__all__ = ["ProjectedScan", "project_scan", "normalised_bounds"]


@dataclass(frozen=True, eq=False)
class ProjectedScan:
    """A scan seen from one camera.

    ``depth`` (H, W) float32 metres (0 = none); ``time_ns`` (H, W) int64 capture time of the point kept (0 = none);
    ``index`` (H, W) int32 index into the scan's points (-1 = none). Counts: ``n_points`` in the scan,
    ``n_invalid`` non-finite, ``n_behind`` at or behind ``min_depth_m``, ``n_outside`` outside the image,
    ``n_hidden`` lost the z-test to a nearer point on the same pixel; ``n_pixels`` pixels with a point.
    """

    depth: np.ndarray
    time_ns: np.ndarray
    index: np.ndarray
    n_points: int
    n_invalid: int
    n_behind: int
    n_outside: int
    n_hidden: int

    @property
    def n_pixels(self) -> int:
        return self.n_points - self.n_invalid - self.n_behind - self.n_outside - self.n_hidden

    @property
    def no_overlap(self) -> bool:
        """True when no point of the scan falls into this camera (flag for a camera the lidar does not see)."""
        return self.n_pixels == 0

    def counts(self) -> dict[str, int]:
        return {
            "points": self.n_points,
            "invalid": self.n_invalid,
            "behind": self.n_behind,
            "outside": self.n_outside,
            "hidden": self.n_hidden,
            "pixels": self.n_pixels,
        }


_BOUNDS_CACHE: dict[int, tuple[CameraModel, tuple[float, float, float, float]]] = {}


def normalised_bounds(camera: CameraModel, margin: float = 0.25) -> tuple[float, float, float, float]:
    """Ideal normalised (x/z, y/z) bounds of the image, widened by ``margin`` of their span (cached per model).

    Points outside them are dropped before distortion is applied, so a distortion polynomial cannot fold far
    off-image points back into the picture.
    """
    hit = _BOUNDS_CACHE.get(id(camera))
    if hit is not None and hit[0] is camera:
        return hit[1]
    w, h = camera.width, camera.height
    us = np.linspace(-0.5, w - 0.5, 17)
    vs = np.linspace(-0.5, h - 0.5, 17)
    border = np.concatenate(
        [
            np.column_stack([us, np.full_like(us, -0.5)]),
            np.column_stack([us, np.full_like(us, h - 0.5)]),
            np.column_stack([np.full_like(vs, -0.5), vs]),
            np.column_stack([np.full_like(vs, w - 0.5), vs]),
        ]
    )
    xy = camera.undistort_normalised(camera.normalised_from_pixels(border))
    x0, x1 = float(xy[:, 0].min()), float(xy[:, 0].max())
    y0, y1 = float(xy[:, 1].min()), float(xy[:, 1].max())
    mx, my = margin * (x1 - x0), margin * (y1 - y0)
    out = (x0 - mx, x1 + mx, y0 - my, y1 + my)
    if len(_BOUNDS_CACHE) > 64:
        _BOUNDS_CACHE.clear()
    _BOUNDS_CACHE[id(camera)] = (camera, out)
    return out


@njit(cache=True, nogil=True)
def _zbuffer(u, v, z, t, idx, h, w, depth, time_img, index_img):
    hidden = 0
    for i in range(u.shape[0]):
        r = v[i]
        c = u[i]
        d = depth[r, c]
        if d == 0.0 or z[i] < d:
            if d != 0.0:
                hidden += 1
            depth[r, c] = z[i]
            time_img[r, c] = t[i]
            index_img[r, c] = idx[i]
        else:
            hidden += 1
    return hidden


@njit(cache=True, inline="always")
def pixel_from_normalised(x, y, k, dist, has_dist):
    """Ideal normalised coordinates (X/Z, Y/Z) to pixels (u, v) through OpenCV's pinhole distortion (12
    coefficients, OpenCV order, zero-padded) and the 3x3 ``k``; the numba twin of CameraModel's projection."""
    if has_dist:
        r2 = x * x + y * y
        r4 = r2 * r2
        r6 = r4 * r2
        radial = (1 + dist[0] * r2 + dist[1] * r4 + dist[4] * r6) / (
            1 + dist[5] * r2 + dist[6] * r4 + dist[7] * r6
        )
        xy = x * y
        xd = x * radial + 2 * dist[2] * xy + dist[3] * (r2 + 2 * x * x) + dist[8] * r2 + dist[9] * r4
        yd = y * radial + dist[2] * (r2 + 2 * y * y) + 2 * dist[3] * xy + dist[10] * r2 + dist[11] * r4
    else:
        xd = x
        yd = y
    return k[0, 0] * xd + k[0, 1] * yd + k[0, 2], k[1, 1] * yd + k[1, 2]


@njit(cache=True, nogil=True)
def _project_pinhole(
    pts, rot, trans, k, dist, has_dist, bounds, min_depth, t, h, w, depth, time_img, index_img
):
    """Transform, project (OpenCV pinhole distortion, 12 coefficients) and z-buffer in one pass.

    Returns (invalid, behind, outside, hidden) counts.
    """
    invalid = 0
    behind = 0
    outside = 0
    hidden = 0
    x0, x1, y0, y1 = bounds[0], bounds[1], bounds[2], bounds[3]
    for i in range(pts.shape[0]):
        px = np.float64(pts[i, 0])
        py = np.float64(pts[i, 1])
        pz = np.float64(pts[i, 2])
        if not (np.isfinite(px) and np.isfinite(py) and np.isfinite(pz)):
            invalid += 1
            continue
        cx_ = rot[0, 0] * px + rot[0, 1] * py + rot[0, 2] * pz + trans[0]
        cy_ = rot[1, 0] * px + rot[1, 1] * py + rot[1, 2] * pz + trans[1]
        cz_ = rot[2, 0] * px + rot[2, 1] * py + rot[2, 2] * pz + trans[2]
        if not (cz_ > min_depth):
            behind += 1
            continue
        x = cx_ / cz_
        y = cy_ / cz_
        if x < x0 or x > x1 or y < y0 or y > y1:
            outside += 1
            continue
        u, v = pixel_from_normalised(x, y, k, dist, has_dist)
        ui = np.rint(u)
        vi = np.rint(v)
        if not (ui >= 0 and ui < w and vi >= 0 and vi < h):
            outside += 1
            continue
        r = int(vi)
        c = int(ui)
        z = np.float32(cz_)
        d = depth[r, c]
        if d == 0.0 or z < d:
            if d != 0.0:
                hidden += 1
            depth[r, c] = z
            time_img[r, c] = t[i]
            index_img[r, c] = i
        else:
            hidden += 1
    return invalid, behind, outside, hidden


def project_scan(
    points_in_lidar: np.ndarray,
    camera: CameraModel,
    camera_from_lidar: np.ndarray,
    time_ns: np.ndarray | None = None,
    min_depth_m: float = 0.1,
) -> ProjectedScan:
    """Z-buffered projection of (N, 3) lidar points (metres) into ``camera``; never raises on bad points.

    Non-finite points, points closer than ``min_depth_m`` along the camera axis (or behind it) and points outside
    the image are counted and skipped. ``time_ns`` (N,) int64 per-point capture times (0 when not given).
    """
    h, w = camera.height, camera.width
    depth = np.zeros((h, w), np.float32)
    time_img = np.zeros((h, w), np.int64)
    index_img = np.full((h, w), -1, np.int32)
    p = np.asarray(points_in_lidar).reshape(-1, 3)
    n = p.shape[0]
    if n == 0:
        return ProjectedScan(depth, time_img, index_img, 0, 0, 0, 0, 0)
    if camera.model == "pinhole":
        t = np.asarray(camera_from_lidar, dtype=np.float64)
        times = np.zeros(n, np.int64) if time_ns is None else np.asarray(time_ns, dtype=np.int64).reshape(-1)
        d12 = np.zeros(12)
        d12[: camera.dist.size] = camera.dist
        inv, beh, out, hid = _project_pinhole(
            np.ascontiguousarray(p, dtype=np.float32),
            np.ascontiguousarray(t[:3, :3]),
            np.ascontiguousarray(t[:3, 3]),
            camera.K,
            d12,
            camera.has_distortion,
            np.array(normalised_bounds(camera)),
            float(min_depth_m),
            times,
            h,
            w,
            depth,
            time_img,
            index_img,
        )
        return ProjectedScan(depth, time_img, index_img, n, int(inv), int(beh), int(out), int(hid))
    p = p.astype(np.float64)
    finite = np.isfinite(p).all(axis=1)
    n_invalid = int(n - finite.sum())
    t = np.asarray(camera_from_lidar, dtype=np.float64)
    with np.errstate(invalid="ignore"):
        pc = p @ t[:3, :3].T + t[:3, 3]
    z = pc[:, 2]
    front = finite & (z > min_depth_m)
    n_behind = int(finite.sum() - front.sum())
    sel = np.flatnonzero(front)
    zs = z[sel]
    x = pc[sel, 0] / zs
    y = pc[sel, 1] / zs
    x0, x1, y0, y1 = normalised_bounds(camera)
    near = (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    sel, zs, x, y = sel[near], zs[near], x[near], y[near]
    uv = camera.pixels_from_normalised(camera.distort_normalised(np.column_stack([x, y])))
    ui = np.rint(uv[:, 0])
    vi = np.rint(uv[:, 1])
    inside = (ui >= 0) & (ui < w) & (vi >= 0) & (vi < h)
    n_outside = int(front.sum() - inside.sum())
    sel = sel[inside]
    tt = (
        np.zeros(sel.size, np.int64)
        if time_ns is None
        else np.asarray(time_ns, dtype=np.int64).reshape(-1)[sel]
    )
    hidden = _zbuffer(
        ui[inside].astype(np.int32),
        vi[inside].astype(np.int32),
        zs[inside].astype(np.float32),
        tt,
        sel.astype(np.int32),
        h,
        w,
        depth,
        time_img,
        index_img,
    )
    return ProjectedScan(depth, time_img, index_img, n, n_invalid, n_behind, n_outside, int(hidden))
