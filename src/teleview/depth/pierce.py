"""Pierce-through removal: drop background points that show through the gaps between foreground points.

A lidar standing apart from a camera sees past the edges of near objects; projected into the camera, those far
points land between the (sparse) points of the near surface, where the camera sees the near surface. A point at
depth z is a pierce-through point when nearer points (by more than ``gap = max(min_gap_m, rel_gap * z)``) lie in
two opposite quadrants of a window around it: top-left and bottom-right, or top-right and bottom-left. A point just
beside an edge has near points on one side only and is kept. The window is about one and a half times the lidar's
point spacing in the image (:func:`window_for`), so a continuous surface has points in every quadrant.

Each quadrant minimum is one ``cv2.erode`` of the whole image (a rectangle anchored at a corner), so the cost does
not depend on the number of points.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from teleview.geometry import CameraModel, normalised_grid

__all__ = ["PierceConfig", "PierceResult", "remove_pierce_through", "remove_behind_boxes", "window_for"]

_FAR = np.float32(1e9)


@dataclass(frozen=True)
class PierceConfig:
    """Window half-sizes in pixels (columns, rows) and the depth gap that makes a point background."""

    half_width_px: int = 8
    half_height_px: int = 12
    min_gap_m: float = 0.3
    rel_gap: float = 0.05


@dataclass(frozen=True, eq=False)
class PierceResult:
    """``depth`` with pierce-through points set to 0; ``removed`` (H, W) bool; ``n_removed`` and ``n_kept``."""

    depth: np.ndarray
    removed: np.ndarray
    n_removed: int
    n_kept: int


def window_for(
    camera: CameraModel,
    columns: int | None,
    beams: int | None,
    vertical_fov_deg: tuple[float, float] | None,
    factor: float = 1.5,
    scale: float = 1.0,
    base: PierceConfig = PierceConfig(),
) -> PierceConfig:
    """A :class:`PierceConfig` whose window is ``factor`` times the lidar's point spacing in this camera.

    Spacing: the lidar's angular step (360 deg / columns, vertical field / (beams - 1)) times the focal length,
    times ``scale`` when the depth image is a scaled copy of the camera. Unknown lidar geometry keeps ``base``.
    """
    hw, hh = base.half_width_px, base.half_height_px
    if columns and columns > 0:
        hw = max(1, math.ceil(factor * camera.fx * scale * 2 * math.pi / columns))
    if beams and beams > 1 and vertical_fov_deg is not None:
        span = math.radians(abs(vertical_fov_deg[1] - vertical_fov_deg[0])) / (beams - 1)
        hh = max(1, math.ceil(factor * camera.fy * scale * span))
    return PierceConfig(hw, hh, base.min_gap_m, base.rel_gap)


def remove_pierce_through(depth: np.ndarray, config: PierceConfig = PierceConfig()) -> PierceResult:
    """Remove pierce-through points from a sparse (H, W) float32 depth image (metres, 0 = none)."""
    d = np.ascontiguousarray(depth, dtype=np.float32)
    src = np.empty_like(d)
    n = _far_where_empty(d, src)
    if n == 0:
        return PierceResult(d.copy(), np.zeros(d.shape, bool), 0, 0)
    w, h = int(config.half_width_px), int(config.half_height_px)
    kernel = np.ones((h + 1, w + 1), np.uint8)
    # anchor (ax, ay): the erosion at x covers src[x - ax .. x - ax + w], so anchor (w, h) is the top-left quadrant
    q = [
        cv2.erode(src, kernel, anchor=anchor, borderType=cv2.BORDER_CONSTANT, borderValue=float(_FAR))
        for anchor in ((w, h), (0, 0), (0, h), (w, 0))
    ]
    out = np.empty_like(d)
    removed = np.empty(d.shape, np.bool_)
    k = _pierce_through(d, *q, np.float32(config.min_gap_m), np.float32(config.rel_gap), out, removed)
    return PierceResult(out, removed, int(k), n - int(k))


@njit(cache=True, nogil=True)
def _far_where_empty(d, src):
    """src = d where there is a point, far elsewhere; returns the number of points."""
    n = 0
    for r in range(d.shape[0]):
        for c in range(d.shape[1]):
            if d[r, c] > 0:
                src[r, c] = d[r, c]
                n += 1
            else:
                src[r, c] = _FAR
    return n


@njit(cache=True, nogil=True)
def _pierce_through(d, tl, br, tr, bl, min_gap, rel_gap, out, removed):
    """A point is removed when nearer points (by the gap) lie in two opposite quadrants; ``out`` is ``d``
    without them. float32 arithmetic, as the NumPy form it replaced. Returns the number removed."""
    k = 0
    for r in range(d.shape[0]):
        for c in range(d.shape[1]):
            z = d[r, c]
            gone = False
            if z > 0:
                thresh = z - max(min_gap, rel_gap * z)
                gone = (tl[r, c] < thresh and br[r, c] < thresh) or (tr[r, c] < thresh and bl[r, c] < thresh)
            removed[r, c] = gone
            if gone:
                out[r, c] = 0
                k += 1
            else:
                out[r, c] = z
    return k


def remove_behind_boxes(
    depth: np.ndarray, camera: CameraModel, boxes, min_gap_m: float = 0.1
) -> PierceResult:
    """Remove points that lie behind a known solid box as this camera sees it (for example the machine's boom,
    which the lidar may barely see, so no near lidar points would reveal the points behind it).

    ``camera`` must match ``depth``'s resolution (use ``CameraModel.scaled``); ``boxes`` are rig-frame
    :class:`~teleview.rig.Box` objects (the camera pose is ``rig_from_camera``). A point is removed when the
    camera ray through its pixel enters a box more than ``min_gap_m`` nearer than the point (depth along z).
    """
    d = np.ascontiguousarray(depth, dtype=np.float32)
    bl = list(boxes.values() if hasattr(boxes, "values") else boxes) if boxes else []
    if not bl:
        n = int(np.count_nonzero(d > 0))
        return PierceResult(d.copy(), np.zeros(d.shape, bool), 0, n)
    box_from_cam = np.array([np.linalg.inv(b.rig_from_box) @ camera.world_from_camera for b in bl])
    half = np.array([np.asarray(b.size_m, dtype=np.float64) / 2 for b in bl])
    out = np.empty_like(d)
    removed = np.empty(d.shape, np.bool_)
    n, k = _behind_boxes(
        d, normalised_grid(camera, *d.shape), box_from_cam, half, float(min_gap_m), out, removed
    )
    return PierceResult(out, removed, int(k), int(n - k))


@njit(cache=True, nogil=True, error_model="numpy")
def _behind_boxes(d, rays, box_from_cam, half, min_gap, out, removed):
    """Per point: the depth where the camera ray (z = 1, so the ray parameter is the depth) enters the nearest
    box (slab test in each box's frame, axes the ray is parallel to ignored as NaN); removed when the point lies
    more than ``min_gap`` behind it. Returns (points, removed)."""
    n = 0
    k = 0
    nb = box_from_cam.shape[0]
    for r in range(d.shape[0]):
        for c in range(d.shape[1]):
            z = d[r, c]
            out[r, c] = z
            removed[r, c] = False
            if not (z > 0):
                continue
            n += 1
            x, y = rays[r, c, 0], rays[r, c, 1]
            hit_depth = np.inf
            for b in range(nb):
                m = box_from_cam[b]
                t_near = -np.inf
                t_far = np.inf
                seen_near = False
                seen_far = False
                for a in range(3):
                    o = m[a, 3]
                    dirn = m[a, 0] * x + m[a, 1] * y + m[a, 2]
                    t1 = (-half[b, a] - o) / dirn
                    t2 = (half[b, a] - o) / dirn
                    lo = min(t1, t2)
                    hi = max(t1, t2)
                    if not np.isnan(lo):
                        t_near = lo if not seen_near else max(t_near, lo)
                        seen_near = True
                    if not np.isnan(hi):
                        t_far = hi if not seen_far else min(t_far, hi)
                        seen_far = True
                if not seen_near:
                    t_near = np.nan
                if not seen_far:
                    t_far = np.nan
                if t_near <= t_far and t_far > 0:
                    hit_depth = min(hit_depth, max(t_near, 0.0))
            if np.float64(z) > hit_depth + min_gap:
                removed[r, c] = True
                out[r, c] = 0
                k += 1
    return n, k
