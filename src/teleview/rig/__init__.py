"""Rig description (cameras, lidars, occluders, timing) and its file formats."""

from .kitti import (
    KittiObjectCalib,
    KittiRawCalib,
    kitti_object_rig,
    kitti_raw_rig,
    read_kitti_object_calib,
    read_kitti_raw_calib,
)
from .load import load_rig
from .model import Box, CameraSpec, LidarSpec, Rig, RigError
from .opencv_fs import read_opencv_rig
from .ros_yaml import (
    camera_info_rig,
    camera_info_yaml,
    kalibr_camchain_yaml,
    read_kalibr_rig,
    with_camera_info,
)
from .toml_io import read_rig_toml, rig_from_toml, rig_to_toml, save_rig

__all__ = [
    "Box",
    "CameraSpec",
    "LidarSpec",
    "Rig",
    "RigError",
    "rig_to_toml",
    "rig_from_toml",
    "save_rig",
    "read_rig_toml",
    "load_rig",
    "KittiObjectCalib",
    "KittiRawCalib",
    "read_kitti_object_calib",
    "kitti_object_rig",
    "read_kitti_raw_calib",
    "kitti_raw_rig",
    "read_opencv_rig",
    "camera_info_rig",
    "camera_info_yaml",
    "with_camera_info",
    "read_kalibr_rig",
    "kalibr_camchain_yaml",
]
