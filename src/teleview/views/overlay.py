"""Draw lidar points into a camera image, coloured by depth (for inspection and the demo)."""

from __future__ import annotations

import cv2
import numba
import numpy as np

from teleview.geometry import CameraModel, transform_points

__all__ = ["scan_pixels", "draw_points", "colourise_depth", "value_colours"]


def scan_pixels(points_in_lidar: np.ndarray, camera: CameraModel, rig_from_lidar: np.ndarray):
    """Where lidar points fall in ``camera`` (pose = rig_from_camera), as a list for drawing: (pixels (M, 2)
    float64, depth_m (M,)) of the points in front of the camera and inside the image, every one (no z-buffer;
    :func:`teleview.depth.project_scan` makes the z-buffered depth image). Non-finite points are dropped.
    """
    p = np.asarray(points_in_lidar, dtype=np.float64)
    p = p[np.all(np.isfinite(p), axis=1)]
    uv, depth = camera.project(transform_points(rig_from_lidar, p))
    keep = (depth > 0) & camera.in_image(uv)
    return uv[keep], depth[keep]


_JET_RGB = (
    cv2.applyColorMap(np.arange(256, dtype=np.uint8).reshape(-1, 1), cv2.COLORMAP_JET)
    .reshape(-1, 3)[:, ::-1]
    .copy()
)


def value_colours(values: np.ndarray, near: float, far: float) -> np.ndarray:
    """(N,) values to (N, 3) uint8 RGB by the one colour map of depth tiles and drawn points (OpenCV's JET):
    ``near`` red, ``far`` blue, clipped (level 255 (1 - (value - near) / (far - near))); ``near`` may be the
    larger (high intensity red)."""
    v = np.asarray(values, dtype=np.float64)
    span = far - near if abs(far - near) > 1e-12 else 1e-12
    level = np.clip(255.0 - (v - near) / span * 255.0, 0.0, 255.0).astype(np.intp)
    return _JET_RGB[level]


@numba.njit(cache=True, nogil=True)
def _colour_depth(depth, lut, max_depth_m, out):  # pragma: no cover - compiled
    for r in range(depth.shape[0]):
        for c in range(depth.shape[1]):
            z = depth[r, c]
            if z > 0:
                level = min(max(255.0 - z / max_depth_m * 255.0, 0.0), 255.0)
                colour = lut[int(level)]
                out[r, c, 0] = colour[0]
                out[r, c, 1] = colour[1]
                out[r, c, 2] = colour[2]
            else:
                out[r, c, 0] = 0
                out[r, c, 1] = 0
                out[r, c, 2] = 0


def colourise_depth(depth_m: np.ndarray, max_depth_m: float = 30.0) -> np.ndarray:
    """(H, W) metres to RGB by OpenCV's JET map, near = red, far = blue (level 255 (1 - depth / max_depth_m),
    clipped); unknown (0) = black. The colours of :func:`draw_points`."""
    depth = np.ascontiguousarray(depth_m, dtype=np.float32)
    out = np.empty((*depth.shape, 3), np.uint8)
    _colour_depth(depth, _JET_RGB, float(max_depth_m), out)
    return out


@numba.njit(cache=True, nogil=True)
def _splat(out, rows, cols, depth, lut, max_depth_m, radius_px):  # pragma: no cover - compiled
    h, w = out.shape[0], out.shape[1]
    zbuf = np.full((h, w), np.inf, dtype=np.float32)
    for i in range(rows.shape[0]):
        z = depth[i]
        level = 255.0 - z / max_depth_m * 255.0
        level = min(max(level, 0.0), 255.0)
        colour = lut[int(level)]
        for r in range(max(rows[i] - radius_px + 1, 0), min(rows[i] + radius_px, h)):
            for c in range(max(cols[i] - radius_px + 1, 0), min(cols[i] + radius_px, w)):
                if z < zbuf[r, c]:
                    zbuf[r, c] = z
                    out[r, c, 0] = colour[0]
                    out[r, c, 1] = colour[1]
                    out[r, c, 2] = colour[2]


def draw_points(
    image: np.ndarray, pixels: np.ndarray, depth_m: np.ndarray, max_depth_m: float = 30.0, radius_px: int = 1
) -> np.ndarray:
    """A copy of the RGB ``image`` with points drawn as (2r-1)-pixel squares, near = red, far = blue (OpenCV's
    JET map); where squares overlap the nearer point wins."""
    out = np.array(image, copy=True)
    if len(pixels) == 0:
        return out
    rc = np.rint(np.asarray(pixels, dtype=np.float64)[:, ::-1]).astype(np.int64)
    _splat(
        out,
        rc[:, 0].copy(),
        rc[:, 1].copy(),
        np.asarray(depth_m, dtype=np.float32),
        _JET_RGB,
        float(max_depth_m),
        int(radius_px),
    )
    return out
