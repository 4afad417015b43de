"""Image resampling for the views; the cached per-pixel rays are :func:`teleview.geometry.normalised_grid`."""

from __future__ import annotations

import cv2
import numpy as np

from teleview.geometry import normalised_grid

__all__ = ["normalised_grid", "resize_to"]


def resize_to(array: np.ndarray, height: int, width: int, nearest: bool = False) -> np.ndarray:
    """Resize an image or depth map to ``height`` x ``width`` (area for shrinking colour, nearest for depth)."""
    if array.shape[0] == height and array.shape[1] == width:
        return array
    if nearest:
        interp = cv2.INTER_NEAREST
    elif array.shape[0] > height:
        interp = cv2.INTER_AREA
    else:
        interp = cv2.INTER_LINEAR
    return cv2.resize(array, (width, height), interpolation=interp)
