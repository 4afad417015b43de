"""Where the occluder is: the rig's occluder boxes (``Rig.occluders``) against a scan's points and in a camera's
pixels. The per-scan part of occluder removal, used by the depth of what lies behind the occluder and by the
refill (:mod:`teleview.views.occluder`).

The occluder is a 3D region of the rig frame (boxes). Lidar points inside it mark it: projected into a camera and
closed with a kernel about the lidar's point spacing, or as the silhouette of each box the lidar sees, they give the
occluder's pixel mask.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from teleview.geometry import CameraModel, invert, transform_points
from teleview.rig import Box

__all__ = [
    "OccluderConfig",
    "points_in_occluders",
    "lidar_points_in_rig",
    "box_silhouette",
    "occluder_mask",
]


@dataclass(frozen=True)
class OccluderConfig:
    """``region``: ``"box"`` (mask the silhouette of an occluder box the lidar sees at least ``min_points`` points
    in) or ``"points"`` (mask the footprints of those points); ``point_margin_m``: how far outside a box a lidar
    point still counts as the occluder's (range noise); ``close_px``: (columns, rows) half-size of the kernel that joins the occluder's projected points into a
    region (about the lidar's point spacing); ``margin_px`` extra dilation; ``feather_px`` seam width;
    ``visibility_rel``: B sees a point when B's depth there is at least (1 - visibility_rel) times its depth;
    ``threads``: the refill from B runs over this many bands of the pixels (the result does not depend on it)."""

    region: str = "box"
    min_points: int = 5
    point_margin_m: float = 0.15
    close_px: tuple[int, int] = (6, 8)
    margin_px: int = 3
    feather_px: int = 6
    visibility_rel: float = 0.05
    threads: int = 2


def points_in_occluders(
    points_in_rig: np.ndarray, boxes: Mapping[str, Box] | list[Box], margin_m: float = 0.0
) -> np.ndarray:
    """(N,) bool: the points (rig frame, metres) inside any occluder box grown by ``margin_m`` on every side
    (the lidar's range noise scatters the occluder's own points about its surface); non-finite points are outside."""
    p = np.asarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    inside = np.zeros(p.shape[0], bool)
    finite = np.isfinite(p).all(axis=1)
    q = p[finite]
    for box in boxes.values() if isinstance(boxes, Mapping) else boxes:
        box_from_rig = invert(box.rig_from_box)
        local = q @ box_from_rig[:3, :3].T + box_from_rig[:3, 3]
        half = np.asarray(box.size_m) / 2 + margin_m
        inside[finite] |= np.all(np.abs(local) <= half, axis=1)
    return inside


@njit(cache=True, nogil=True)
def _rig_and_boxes(pts, rig_from_lidar, box_from_rig, half, out, finite, inside):
    for i in range(pts.shape[0]):
        x = np.float64(pts[i, 0])
        y = np.float64(pts[i, 1])
        z = np.float64(pts[i, 2])
        ok = np.isfinite(x) and np.isfinite(y) and np.isfinite(z)
        finite[i] = ok
        if not ok:
            out[i, 0] = np.nan
            out[i, 1] = np.nan
            out[i, 2] = np.nan
            continue
        for r in range(3):
            out[i, r] = (
                rig_from_lidar[r, 0] * x
                + rig_from_lidar[r, 1] * y
                + rig_from_lidar[r, 2] * z
                + rig_from_lidar[r, 3]
            )
        for b in range(box_from_rig.shape[0]):
            ins = True
            for r in range(3):
                q = (
                    box_from_rig[b, r, 0] * out[i, 0]
                    + box_from_rig[b, r, 1] * out[i, 1]
                    + box_from_rig[b, r, 2] * out[i, 2]
                    + box_from_rig[b, r, 3]
                )
                if abs(q) > half[b, r]:
                    ins = False
                    break
            if ins:
                inside[i] = True
                break


def lidar_points_in_rig(
    points_in_lidar: np.ndarray,
    rig_from_lidar: np.ndarray,
    boxes: Mapping[str, Box] | list[Box] | None = None,
    margin_m: float = 0.0,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """One pass over a scan: (points in the rig frame (N, 3) float64, NaN where not finite; finite (N,) bool;
    inside any occluder box grown by ``margin_m`` (N,) bool)."""
    p = np.ascontiguousarray(np.asarray(points_in_lidar).reshape(-1, 3), dtype=np.float32)
    bl = [] if boxes is None else list(boxes.values() if isinstance(boxes, Mapping) else boxes)
    bfr = np.array([invert(b.rig_from_box) for b in bl]).reshape(-1, 4, 4)
    half = np.array([np.asarray(b.size_m) / 2 + margin_m for b in bl]).reshape(-1, 3)
    out = np.empty((p.shape[0], 3), np.float64)
    finite = np.empty(p.shape[0], np.bool_)
    inside = np.zeros(p.shape[0], np.bool_)
    _rig_and_boxes(p, np.asarray(rig_from_lidar, dtype=np.float64), bfr, half, out, finite, inside)
    return out, finite, inside


def box_silhouette(
    box: Box, camera: CameraModel, height: int | None = None, width: int | None = None
) -> np.ndarray:
    """(H, W) bool pixels of ``camera`` (optionally resampled to ``height`` x ``width``) covered by the box.

    The box's surface is sampled on a grid; the projected samples in front of the camera are filled as a convex
    polygon (the silhouette of a convex body seen from outside it).
    """
    h = camera.height if height is None else height
    w = camera.width if width is None else width
    g = np.linspace(-0.5, 0.5, 9)
    a, b = np.meshgrid(g, g)
    a, b = a.ravel(), b.ravel()
    faces = []
    for axis in range(3):
        for sign in (-0.5, 0.5):
            f = np.zeros((a.size, 3))
            f[:, axis] = sign
            f[:, (axis + 1) % 3] = a
            f[:, (axis + 2) % 3] = b
            faces.append(f)
    unit = np.concatenate(faces) * np.asarray(box.size_m)
    pts = transform_points(box.rig_from_box, unit)
    uv, z = camera.project(pts)
    ok = (z > 0.05) & np.isfinite(uv).all(axis=1)
    mask = np.zeros((h, w), np.uint8)
    if ok.sum() < 3:
        return mask.astype(bool)
    sx, sy = w / camera.width, h / camera.height
    q = np.column_stack([(uv[ok, 0] + 0.5) * sx - 0.5, (uv[ok, 1] + 0.5) * sy - 0.5])
    q = np.clip(q, -4 * max(w, h), 4 * max(w, h))
    hull = cv2.convexHull(np.rint(q * 16).astype(np.int32))
    cv2.fillConvexPoly(mask, hull, 1, lineType=cv2.LINE_8, shift=4)
    return mask.astype(bool)


def occluder_mask(
    points_in_rig: np.ndarray,
    camera: CameraModel,
    height: int | None = None,
    width: int | None = None,
    config: OccluderConfig = OccluderConfig(),
    boxes: Mapping[str, Box] | None = None,
) -> np.ndarray:
    """(H, W) bool mask of the occluder in ``camera`` (optionally at a scaled ``height`` x ``width``).

    ``points_in_rig``: the lidar points inside the occluder region. ``config.region``: ``"box"`` masks the
    silhouette of each box that holds at least ``config.min_points`` of them (the lidar may see only part of the
    occluder); ``"points"`` masks the footprints of the points themselves, closed with the lidar-spacing kernel.
    Either way the mask is dilated by ``config.margin_px``.
    """
    h = camera.height if height is None else height
    w = camera.width if width is None else width
    sx, sy = w / camera.width, h / camera.height
    mask = np.zeros((h, w), np.uint8)
    p = np.asarray(points_in_rig, dtype=np.float64).reshape(-1, 3)
    p = p[np.isfinite(p).all(axis=1)]
    if config.region == "box" and boxes:
        for box in boxes.values():
            if int(points_in_occluders(p, [box], config.point_margin_m).sum()) >= config.min_points:
                mask |= box_silhouette(box, camera, h, w).astype(np.uint8)
    elif p.shape[0]:
        uv, z = camera.project(p)
        ok = (z > 0.05) & np.isfinite(uv).all(axis=1)
        u = np.rint((uv[ok, 0] + 0.5) * sx - 0.5).astype(np.int64)
        v = np.rint((uv[ok, 1] + 0.5) * sy - 0.5).astype(np.int64)
        inside = (u >= 0) & (u < w) & (v >= 0) & (v < h)
        mask[v[inside], u[inside]] = 1
        cw = max(1, round(config.close_px[0] * sx))
        ch = max(1, round(config.close_px[1] * sy))
        kernel = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * cw + 1, 2 * ch + 1))
        mask = cv2.morphologyEx(mask, cv2.MORPH_CLOSE, kernel)
        # a point marks the pixels around it (half the spacing)
        grow = cv2.getStructuringElement(cv2.MORPH_RECT, (2 * (cw // 2) + 1, 2 * (ch // 2) + 1))
        mask = cv2.dilate(mask, grow)
    m = max(0, round(config.margin_px * min(sx, sy)))
    if m and mask.any():
        mask = cv2.dilate(mask, cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * m + 1, 2 * m + 1)))
    return mask.astype(bool)
