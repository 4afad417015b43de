"""Ground plane from the live scan, and depth seeds for the ground the lidar cannot see.

A spinning lidar mounted high misses the ground near the machine (below its lowest beam), exactly where a boom
hides it from a camera. The ground plane is fitted to the current scan's lowest points (rig frame, z up), and
in each camera the pixels below the lowest projected lidar point of their column get sparse depth samples from
the plane, so depth completion has something true to interpolate there. No model is built in advance.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from teleview.geometry import CameraModel

__all__ = ["GroundPlane", "fit_ground_plane", "seed_ground"]


@dataclass(frozen=True)
class GroundPlane:
    """The plane ``normal . p + offset = 0`` in the rig frame (unit normal pointing up); ``inliers`` used."""

    normal: tuple[float, float, float]
    offset: float
    inliers: int
    rms_m: float


def fit_ground_plane(
    points_in_rig: np.ndarray,
    band_m: float = 0.25,
    inlier_m: float = 0.04,
    max_tilt_deg: float = 15.0,
    min_inliers: int = 200,
    select: np.ndarray | None = None,
) -> GroundPlane | None:
    """Least-squares plane z = a x + b y + c through the lowest ``band_m`` of the points, refitted on the points
    within ``inlier_m`` of it (the threshold shrinks from the band to ``inlier_m`` over the iterations, so points
    of walls that reach the floor drop out). Points that are not finite, and with ``select`` ((N,) bool) those
    not selected, are left out.

    Returns ``None`` (no plane) with fewer than ``min_inliers`` inliers or a normal tilted more than
    ``max_tilt_deg`` from rig z.
    """
    p = np.ascontiguousarray(np.asarray(points_in_rig, dtype=np.float64).reshape(-1, 3))
    use = np.ones(p.shape[0], np.bool_) if select is None else np.ascontiguousarray(select, dtype=np.bool_)
    if use.shape != (p.shape[0],):
        raise ValueError(f"fit_ground_plane: select must be ({p.shape[0]},) bool, got {use.shape}")
    z = _usable_heights(p, use)
    if z.shape[0] < min_inliers:
        return None
    z0 = np.percentile(z, 2.0)
    base = _rows_below(p, use, z0 + band_m)
    if base.shape[0] < min_inliers:
        return None
    coef, inliers, rms = _fit_trimmed(
        np.ascontiguousarray(base), np.geomspace(band_m, inlier_m, 5), min_inliers
    )
    if inliers < min_inliers:
        return None
    n = np.array([-coef[0], -coef[1], 1.0])
    norm = float(np.linalg.norm(n))
    n /= norm
    if np.degrees(np.arccos(min(1.0, n[2]))) > max_tilt_deg:
        return None
    return GroundPlane(
        (float(n[0]), float(n[1]), float(n[2])), float(-coef[2] / norm), int(inliers), float(rms)
    )


@njit(cache=True, nogil=True, inline="always")
def _usable(p, use, i, z_max):
    """Row i is selected, finite, and below ``z_max``."""
    return (
        use[i] and np.isfinite(p[i, 0]) and np.isfinite(p[i, 1]) and np.isfinite(p[i, 2]) and p[i, 2] < z_max
    )


@njit(cache=True, nogil=True)
def _usable_heights(p, use):
    """z of the selected rows whose three coordinates are finite, in row order."""
    n = 0
    z = np.empty(p.shape[0])
    for i in range(p.shape[0]):
        if _usable(p, use, i, np.inf):
            z[n] = p[i, 2]
            n += 1
    return z[:n]


@njit(cache=True, nogil=True)
def _rows_below(p, use, z_max):
    """The selected, finite rows with z below ``z_max``, in row order ((M, 3) float64)."""
    keep = np.zeros(p.shape[0], np.bool_)
    n = 0
    for i in range(p.shape[0]):
        keep[i] = _usable(p, use, i, z_max)
        n += keep[i]
    out = np.empty((n, 3))
    k = 0
    for i in range(p.shape[0]):
        if keep[i]:
            out[k, 0] = p[i, 0]
            out[k, 1] = p[i, 1]
            out[k, 2] = p[i, 2]
            k += 1
    return out


@njit(cache=True, nogil=True)
def _fit_plane(p, keep):
    """Least squares z = a x + b y + c over the kept points, by the normal equations (x, y in metres of a rig:
    well conditioned), centred on their mean for accuracy."""
    n = 0
    mx = my = mz = 0.0
    for i in range(p.shape[0]):
        if keep[i]:
            n += 1
            mx += p[i, 0]
            my += p[i, 1]
            mz += p[i, 2]
    mx, my, mz = mx / n, my / n, mz / n
    sxx = sxy = syy = sxz = syz = 0.0
    for i in range(p.shape[0]):
        if keep[i]:
            x, y, z = p[i, 0] - mx, p[i, 1] - my, p[i, 2] - mz
            sxx += x * x
            sxy += x * y
            syy += y * y
            sxz += x * z
            syz += y * z
    det = sxx * syy - sxy * sxy
    coef = np.zeros(3)
    if det > 0:
        coef[0] = (sxz * syy - syz * sxy) / det
        coef[1] = (syz * sxx - sxz * sxy) / det
    coef[2] = mz - coef[0] * mx - coef[1] * my
    return coef


@njit(cache=True, nogil=True)
def _fit_trimmed(base, thresholds, min_inliers):
    """Fit to all of ``base``, then refit on the points within each threshold of the previous fit in turn.
    Returns (coef (a, b, c), inliers of the last fit (0 when too few: stop), rms of their residuals in metres)."""
    m = base.shape[0]
    keep = np.ones(m, np.bool_)
    coef = _fit_plane(base, keep)
    for thr in thresholds:
        k = 0
        for i in range(m):
            keep[i] = abs(base[i, 2] - (coef[0] * base[i, 0] + coef[1] * base[i, 1] + coef[2])) < thr
            k += keep[i]
        if k < min_inliers:
            return coef, 0, 0.0
        coef = _fit_plane(base, keep)
    k = 0
    ss = 0.0
    for i in range(m):
        if keep[i]:
            r = base[i, 2] - (coef[0] * base[i, 0] + coef[1] * base[i, 1] + coef[2])
            ss += r * r
            k += 1
    return coef, k, np.sqrt(ss / k)


@njit(cache=True)
def _plane_depth(grid, r, c, n_cam, d_cam, max_depth):
    den = n_cam[0] * grid[r, c, 0] + n_cam[1] * grid[r, c, 1] + n_cam[2]
    if den >= -1e-6:
        return 0.0
    z = -d_cam / den
    return z if z <= max_depth else 0.0


@njit(cache=True)
def _seed(sparse, grid, n_cam, d_cam, stride_r, stride_c, margin, max_depth, agree_rel):
    h, w = sparse.shape
    src = sparse.copy()
    added = 0
    below = np.empty(h, np.int64)
    for c in range(0, w, stride_c):
        # lowest row (largest index) with a lidar sample near this column
        low = -1
        for cc in range(max(0, c - stride_c), min(w, c + stride_c + 1)):
            for r in range(h - 1, low, -1):
                if src[r, cc] > 0:
                    low = r
                    break
        # next sample at or below each row in this column
        nxt = -1
        for r in range(h - 1, -1, -1):
            if src[r, c] > 0:
                nxt = r
            below[r] = nxt
        above = -1
        start = low + margin if low >= 0 else 0
        for r in range(h):
            if src[r, c] > 0:
                above = r
                continue
            if (r - start) % stride_r != 0:
                continue
            z = _plane_depth(grid, r, c, n_cam, d_cam, max_depth)
            if z <= 0:
                continue
            ok = r >= start
            if not ok and agree_rel > 0 and above >= 0 and below[r] >= 0:
                # between two lidar samples of this column that both lie on the plane: ground in between
                za = _plane_depth(grid, above, c, n_cam, d_cam, max_depth)
                zb = _plane_depth(grid, below[r], c, n_cam, d_cam, max_depth)
                ok = (
                    za > 0
                    and zb > 0
                    and abs(src[above, c] - za) <= agree_rel * za
                    and abs(src[below[r], c] - zb) <= agree_rel * zb
                )
            if ok:
                sparse[r, c] = z
                added += 1
    return added


@njit(cache=True, nogil=True)
def _seed_below(sparse, grid, n_cam, d_cam, stride_r, stride_c, margin, max_depth):
    """:func:`_seed` with ``agree_rel`` = 0 (seeds only below each column's lowest lidar sample, nothing between
    samples), in row-major passes: the same seeds, written in a different order."""
    h, w = sparse.shape
    lowest = np.full(w, -1, np.int64)
    for r in range(h):
        for c in range(w):
            if sparse[r, c] > 0:
                lowest[c] = r
    start = np.empty(w, np.int64)
    for c in range(0, w, stride_c):
        low = -1
        for cc in range(max(0, c - stride_c), min(w, c + stride_c + 1)):
            low = max(low, lowest[cc])
        start[c] = low + margin if low >= 0 else 0
    added = 0
    for r in range(h):
        for c in range(0, w, stride_c):
            s = start[c]
            if r < s or (r - s) % stride_r != 0 or sparse[r, c] > 0:
                continue
            z = _plane_depth(grid, r, c, n_cam, d_cam, max_depth)
            if z > 0:
                sparse[r, c] = z
                added += 1
    return added


def seed_ground(
    sparse: np.ndarray,
    camera: CameraModel,
    grid: np.ndarray,
    plane: GroundPlane,
    stride_px: tuple[int, int] = (1, 1),
    margin_px: int = 2,
    max_depth_m: float = 60.0,
    agree_rel: float = 0.0,
) -> int:
    """Add plane depth samples (in place) to ``sparse`` below the lowest lidar sample of each column, and, with
    ``agree_rel`` > 0, between two lidar samples of a column that both lie on the plane (within ``agree_rel`` of
    its depth; off by default: on the sim it did not help the occluder refill).

    ``grid`` (H, W, 2) is the camera's normalised ray grid at ``sparse``'s resolution; ``stride_px`` (rows,
    columns) spaces the seeds. Returns the number of seeds added.
    """
    rig_from_cam = camera.world_from_camera
    n = np.asarray(plane.normal)
    n_cam = rig_from_cam[:3, :3].T @ n
    d_cam = float(n @ rig_from_cam[:3, 3] + plane.offset)
    if d_cam <= 0:  # camera below the ground plane: nothing sensible to seed
        return 0
    args = (
        sparse,
        grid,
        n_cam.astype(np.float64),
        d_cam,
        int(stride_px[0]),
        int(stride_px[1]),
        int(margin_px),
        float(max_depth_m),
    )
    # without the between-samples rule the row-major fast path gives the same seeds
    return int(_seed_below(*args) if agree_rel <= 0 else _seed(*args, float(agree_rel)))
