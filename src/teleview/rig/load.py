"""``load_rig(path)``: read any rig description teleview knows, chosen by extension and content.

- ``*.toml`` (or text starting like one): rig.toml (:mod:`teleview.rig.toml_io`);
- a folder holding ``calib_cam_to_cam.txt`` (or that file, or ``calib_velo_to_cam.txt``): KITTI raw calibration;
- a KITTI object root (a folder with ``calib/``): the first calib file in it;
- a ``*.txt`` with ``P0:`` .. ``Tr_velo_to_cam:`` lines: KITTI object calibration;
- a ROS ``camera_info`` YAML (``image_width``, ``camera_matrix``, ``distortion_coefficients``): a one-camera rig;
- a Kalibr ``camchain.yaml`` (``cam0:`` with ``intrinsics``): its cameras (:mod:`teleview.rig.ros_yaml`);
- ``*.yaml``, ``*.yml``, ``*.xml`` (or text starting ``%YAML`` / ``<?xml``): OpenCV FileStorage stereo calibration.
"""

from __future__ import annotations

from pathlib import Path

from .kitti import kitti_object_rig, kitti_raw_rig
from .model import Rig, RigError
from .opencv_fs import OPENCV_SUFFIXES, read_opencv_rig
from .ros_yaml import camera_info_rig, read_kalibr_rig, yaml_kind
from .toml_io import read_rig_toml

__all__ = ["load_rig", "rig_format"]

_RAW_FILES = ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt", "calib_imu_to_velo.txt")


def rig_format(path: str | Path) -> str:
    """Which reader ``load_rig`` uses: 'rig.toml', 'kitti-raw', 'kitti-object', 'camera-info', 'kalibr' or
    'opencv'."""
    p = Path(path)
    if p.is_dir():
        if (p / "calib_cam_to_cam.txt").is_file():
            return "kitti-raw"
        if (p / "calib").is_dir():
            return "kitti-object"
        raise RigError(
            f"{p}: a folder, but neither a KITTI raw calibration folder (calib_cam_to_cam.txt) nor a KITTI object "
            "root (calib/); expected a rig.toml, KITTI calibration or OpenCV FileStorage file"
        )
    if not p.exists():
        raise RigError(
            f"{p}: file not found (expected a rig.toml, KITTI calibration or OpenCV FileStorage file)"
        )
    suffix = p.suffix.lower()
    if suffix == ".toml":
        return "rig.toml"
    if suffix in (".yaml", ".yml"):
        kind = yaml_kind(p.read_bytes()[:2048].decode("utf-8", errors="replace"))
        return kind or "opencv"
    if suffix in OPENCV_SUFFIXES:
        return "opencv"
    if p.name in _RAW_FILES:
        return "kitti-raw"
    head = p.read_bytes()[:2048].decode("utf-8", errors="replace").lstrip()
    if not head:
        raise RigError(f"{p}: empty file (expected a rig.toml, KITTI calibration or OpenCV FileStorage file)")
    if head.startswith(("%YAML", "<?xml", "<opencv_storage")):
        return "opencv"
    first = head.split(None, 1)[0]
    if first.startswith("P0") or first.startswith(("R0_rect", "Tr_velo")):
        return "kitti-object"
    if first.startswith(("calib_time", "S_00", "K_00")):
        return "kitti-raw"
    if "format" in head and "teleview-rig" in head:
        return "rig.toml"
    raise RigError(
        f"{p}: unknown rig format: expected a .toml rig description, a KITTI calibration (P0: ... or "
        "calib_cam_to_cam.txt) or an OpenCV FileStorage .yaml/.xml"
    )


def load_rig(path: str | Path, **options) -> Rig:
    """Read a rig from ``path`` in any supported format (see the module docstring).

    ``options`` go to the format's reader: ``image_size`` (KITTI object, OpenCV), ``rectified`` (KITTI raw),
    ``translation_scale``/``names`` (OpenCV), ``name``.
    """
    p = Path(path)
    try:
        return _load(p, options)
    except RigError as exc:
        if str(p) in str(exc):
            raise
        raise RigError(f"{p}: {exc}") from None
    except UnicodeDecodeError as exc:
        raise RigError(f"{p}: not UTF-8 text (byte {exc.start}); expected a rig description") from None


def _load(p: Path, options: dict) -> Rig:
    fmt = rig_format(p)
    if fmt == "rig.toml":
        if options:
            raise RigError(f"{p}: rig.toml takes no reader options, got {sorted(options)}")
        return read_rig_toml(p)
    if fmt == "opencv":
        return read_opencv_rig(p, **options)
    if fmt == "camera-info":
        return camera_info_rig(p, **options)
    if fmt == "kalibr":
        return read_kalibr_rig(p, **options)
    if fmt == "kitti-raw":
        return kitti_raw_rig(p if p.is_dir() else p.parent, **options)
    if p.is_dir():
        calibs = sorted((p / "calib").glob("*.txt"))
        if not calibs:
            raise RigError(
                f"{p / 'calib'}: no *.txt calibration files (expected KITTI object calib/NNNNNN.txt)"
            )
        p = calibs[0]
    return kitti_object_rig(p, **options)
