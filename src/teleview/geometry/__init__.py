"""Geometry: camera models, rigid transforms, projection, rays and pixel grids (numpy; OpenCV only to resample an
image). No IO, no other teleview imports."""

from .camera import FISHEYE, PINHOLE, CameraModel
from .grids import normalised_grid, resize_to
from .transforms import (
    CAMERA_FROM_LIDAR_AXES,
    as_transform,
    compose,
    invert,
    is_rigid,
    look_at,
    nearest_rotation,
    rotation_error,
    rotation_from_rpy_deg,
    rotation_from_rvec,
    rotation_x,
    rotation_y,
    rotation_z,
    rpy_deg_from_rotation,
    rvec_from_rotation,
    transform_directions,
    transform_points,
)

__all__ = [
    "CameraModel",
    "normalised_grid",
    "resize_to",
    "PINHOLE",
    "FISHEYE",
    "CAMERA_FROM_LIDAR_AXES",
    "as_transform",
    "compose",
    "invert",
    "is_rigid",
    "look_at",
    "rotation_from_rvec",
    "rotation_from_rpy_deg",
    "rpy_deg_from_rotation",
    "nearest_rotation",
    "rotation_error",
    "rvec_from_rotation",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "transform_directions",
    "transform_points",
]
