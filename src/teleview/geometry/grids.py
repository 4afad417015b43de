"""Pixel grids of a camera at another resolution: the cached per-pixel normalised rays (undistorted x/z, y/z at
every pixel centre, the one ray grid the depth and view stages share) and an image resampled to such a grid."""

from __future__ import annotations

import cv2
import numpy as np

from .camera import CameraModel

__all__ = ["normalised_grid", "resize_to"]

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


def resize_to(array: np.ndarray, height: int, width: int, nearest: bool = False) -> np.ndarray:
    """``array`` (an image or a depth map) resized to ``height`` x ``width``: by area when shrinking colour,
    bilinear when enlarging, nearest with ``nearest`` (depth); returned as is when already that size."""
    if array.shape[0] == height and array.shape[1] == width:
        return array
    if nearest:
        interp = cv2.INTER_NEAREST
    elif array.shape[0] > height:
        interp = cv2.INTER_AREA
    else:
        interp = cv2.INTER_LINEAR
    return cv2.resize(array, (width, height), interpolation=interp)
