"""Cached per-pixel normalised rays of a camera (undistorted x/z, y/z at every pixel centre): the one ray grid the
depth and view stages share."""

from __future__ import annotations

import numpy as np

from .camera import CameraModel

__all__ = ["normalised_grid"]

_CACHE: dict[tuple[int, int, int], tuple[CameraModel, np.ndarray]] = {}


def normalised_grid(camera: CameraModel, height: int, width: int) -> np.ndarray:
    """(height, width, 2) float32 undistorted normalised coordinates of the pixel centres of ``camera`` resampled
    to ``height`` x ``width`` (pixel-centre convention kept), cached per camera object and size."""
    key = (id(camera), height, width)
    hit = _CACHE.get(key)
    if hit is not None and hit[0] is camera:
        return hit[1]
    sx, sy = camera.width / width, camera.height / height
    v, u = np.mgrid[0:height, 0:width].astype(np.float64)
    uv = np.column_stack([((u + 0.5) * sx - 0.5).ravel(), ((v + 0.5) * sy - 0.5).ravel()])
    xy = camera.undistort_normalised(camera.normalised_from_pixels(uv))
    grid = np.ascontiguousarray(xy.reshape(height, width, 2), dtype=np.float32)
    grid.setflags(write=False)
    if len(_CACHE) > 32:
        _CACHE.clear()
    _CACHE[key] = (camera, grid)
    return grid
