"""KITTI calibration files as rigs: the object benchmark's ``calib/*.txt`` and the raw data's calibration folder.

Object benchmark (``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam``, ``Tr_imu_to_velo``): the cameras are the four
*rectified* cameras ``cam0..cam3``. ``P_i = K_i [I | t_i]`` with ``t_i = K_i^-1 P_i[:, 3]``: camera i sits at
``-t_i`` in the rectified reference frame (so ``t_2 - t_0`` is the cam0-cam2 baseline). The rig frame is that
rectified reference frame with the lidar's axes (x forward, y left, z up; origin where ``P0`` puts it, camera 0),
so that every pose is exact: a Velodyne point goes through ``rig_from_lidar = rig_from_rect @ R0_rect @
Tr_velo_to_cam`` and the camera model to exactly KITTI's ``x = P_i R0_rect Tr_velo_to_cam X`` (to float64
rounding). The file holds no image size: pass ``image_size`` (default 1242x375, KITTI's usual size).

Raw data (``calib_cam_to_cam.txt`` with ``S_xx K_xx D_xx R_xx T_xx S_rect_xx R_rect_xx P_rect_xx`` and
``calib_velo_to_cam.txt`` with ``R T``): the cameras are the *unrectified* cameras with their distortion
(``D_xx`` = k1 k2 p1 p2 k3, OpenCV order), or with ``rectified=True`` the rectified ones. The rig frame is the
Velodyne frame. Each camera's ``camera_from_velodyne`` is composed from the file's matrices and its rotation
replaced by the nearest rotation (SVD, as ``cv2.Rodrigues`` does), since the files round to 7 digits.
"""

from __future__ import annotations

import math
import re
import struct
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.fields import hint, unknown
from teleview.geometry import (
    CAMERA_FROM_LIDAR_AXES,
    CameraModel,
    as_transform,
    invert,
    is_rigid,
    nearest_rotation,
    rotation_error,
)

from .model import CameraSpec, LidarSpec, Rig, RigError

__all__ = [
    "KittiObjectCalib",
    "KittiRawCalib",
    "KittiRawCamera",
    "read_kitti_object_calib",
    "kitti_object_rig",
    "read_kitti_raw_calib",
    "kitti_raw_rig",
    "KITTI_IMAGE_SIZE",
    "VELODYNE",
    "png_size",
]

#: (width, height) of most KITTI rectified images; the object calib files do not state it
KITTI_IMAGE_SIZE = (1242, 375)
#: Velodyne HDL-64E as mounted on the KITTI car: 64 beams, +2.0 .. -24.8 degrees, 10 Hz, 120 m
VELODYNE = {"beams": 64, "vertical_fov_deg": (-24.8, 2.0), "rate_hz": 10.0, "max_range_m": 120.0}
CAMERA_RATE_HZ = 10.0

#: rig (lidar-style axes) from the rectified reference camera frame (OpenCV axes): exact 0/±1 entries
RIG_FROM_RECT = invert(CAMERA_FROM_LIDAR_AXES)


# -- the KITTI "KEY: v v v" text format ----------------------------------------------------------------------------
def _read_kv(path: Path, what: str) -> dict[str, str]:
    if path.is_dir():
        raise RigError(f"{path}: is a folder, expected a {what} file")
    if not path.is_file():
        raise RigError(f"{path}: file not found (expected a {what} file)")
    try:
        text = path.read_text(encoding="utf-8")
    except UnicodeDecodeError:
        raise RigError(f"{path}: not a text file (expected a {what} file of 'KEY: numbers' lines)") from None
    if not text.strip():
        raise RigError(f"{path}: empty file (expected a {what} file of 'KEY: numbers' lines)")
    out: dict[str, str] = {}
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        key, sep, value = line.partition(":")
        key = key.strip()
        if not sep or " " in key:
            # KITTI tracking writes "KEY v v v" without the colon
            key, _, value = line.strip().partition(" ")
            sep = ":" if key.isidentifier() else ""
        if not sep or not key or " " in key:
            raise RigError(f"{path}: line {lineno}: expected 'KEY: numbers', got {line[:60]!r}")
        if key in out:
            raise RigError(f"{path}: {key}: appears twice (line {lineno}); expected each key once")
        out[key] = value
    return out


def _values(kv: dict[str, str], key: str, n: int, path: Path, meaning: str = "") -> np.ndarray:
    about = f" ({meaning})" if meaning else ""
    if key not in kv:
        raise RigError(f"{path}: {key}: missing; expected a line '{key}: ' with {n} numbers{about}")
    parts = kv[key].split()
    vals = []
    for i, p in enumerate(parts):
        try:
            v = float(p)
        except ValueError:
            raise RigError(f"{path}: {key}: value {i + 1} is {p!r}, expected a number") from None
        if not math.isfinite(v):
            raise RigError(f"{path}: {key}: value {i + 1} is {p!r}, expected a finite number")
        vals.append(v)
    if len(vals) != n:
        raise RigError(f"{path}: {key}: expected {n} numbers{about}, got {len(vals)}")
    return np.array(vals, dtype=np.float64)


def _rotation(kv, key, n, path, meaning) -> np.ndarray:
    v = _values(kv, key, n, path, meaning)
    m = v.reshape(3, n // 3)
    r = m[:, :3]
    if not is_rigid(as_transform(r)):
        raise RigError(
            f"{path}: {key}: expected a rotation (orthonormal, det +1, to 1e-6); {rotation_error(r)}"
        )
    return m


def _intrinsics_of_projection(p: np.ndarray, key: str, path: Path) -> tuple[np.ndarray, np.ndarray]:
    """Split a rectified 3x4 ``P = K [I | t]`` into K and t (camera_from_reference translation, metres)."""
    k = p[:, :3].copy()
    if not (k[1, 0] == 0 and k[2, 0] == 0 and k[2, 1] == 0 and k[2, 2] == 1 and k[0, 0] > 0 and k[1, 1] > 0):
        raise RigError(
            f"{path}: {key}: expected a rectified projection matrix [[fx, s, cx, a], [0, fy, cy, b], [0, 0, 1, c]] "
            f"with fx, fy > 0, got left 3x3 {k.tolist()}"
        )
    t = np.linalg.solve(k, p[:, 3])
    return k, t


def png_size(path: Path) -> tuple[int, int] | None:
    """(width, height) from a PNG header without decoding it; None when ``path`` is not a readable PNG."""
    try:
        with open(path, "rb") as f:
            head = f.read(24)
    except OSError:
        return None
    if len(head) < 24 or head[:8] != b"\x89PNG\r\n\x1a\n" or head[12:16] != b"IHDR":
        return None
    w, h = struct.unpack(">II", head[16:24])
    return int(w), int(h)


_OBJECT_ALIASES = {"R_rect": "R0_rect", "Tr_velo_cam": "Tr_velo_to_cam", "Tr_imu_velo": "Tr_imu_to_velo"}


# -- object benchmark ----------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class KittiObjectCalib:
    """The matrices of one KITTI object-benchmark calib file, as written (``P[i]`` is 3x4 ``P_i``)."""

    path: Path
    P: tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]
    R0_rect: np.ndarray
    Tr_velo_to_cam: np.ndarray
    Tr_imu_to_velo: np.ndarray | None = None

    @property
    def rect_from_velo(self) -> np.ndarray:
        """4x4 ``R0_rect @ Tr_velo_to_cam``: Velodyne points into the rectified reference camera frame."""
        return as_transform(self.R0_rect) @ np.vstack([self.Tr_velo_to_cam, [0, 0, 0, 1]])

    def velo_to_image(self, camera: int, points_in_velo: np.ndarray) -> np.ndarray:
        """KITTI's own equation ``x = P_i R0_rect Tr_velo_to_cam X`` for (N, 3) points; (N, 2) pixels."""
        x = np.column_stack([np.asarray(points_in_velo, np.float64), np.ones(len(points_in_velo))])
        h = x @ (self.P[camera] @ self.rect_from_velo).T
        return h[:, :2] / h[:, 2:3]


def read_kitti_object_calib(path: str | Path) -> KittiObjectCalib:
    """Parse a KITTI object calib file (``P0..P3``, ``R0_rect``, ``Tr_velo_to_cam`` required)."""
    path = Path(path)
    kv = _read_kv(path, "KITTI object calibration (P0..P3, R0_rect, Tr_velo_to_cam)")
    for alias, key in _OBJECT_ALIASES.items():  # the tracking benchmark's names for the same matrices
        if alias in kv and key not in kv:
            kv[key] = kv.pop(alias)
    ps = []
    for i in range(4):
        key = f"P{i}"
        p = _values(kv, key, 12, path, "3x4 projection matrix, row-major").reshape(3, 4)
        _intrinsics_of_projection(p, key, path)
        ps.append(p)
    r0 = _rotation(kv, "R0_rect", 9, path, "3x3 rectifying rotation, row-major")
    tr = _rotation(kv, "Tr_velo_to_cam", 12, path, "3x4 [R | t], row-major")
    imu = (
        _rotation(kv, "Tr_imu_to_velo", 12, path, "3x4 [R | t], row-major")
        if "Tr_imu_to_velo" in kv
        else None
    )
    known = {"P0", "P1", "P2", "P3", "R0_rect", "Tr_velo_to_cam", "Tr_imu_to_velo"}
    for key in unknown(kv, known):
        raise RigError(f"{path}: {key}: unknown key ({hint(key, known)})")
    return KittiObjectCalib(path, tuple(ps), r0, tr, imu)


def kitti_object_rig(
    calib: KittiObjectCalib | str | Path, image_size: tuple[int, int] | None = None, name: str | None = None
) -> Rig:
    """A rig with the rectified cameras ``cam0..cam3`` and the ``velodyne`` from a KITTI object calib.

    ``image_size`` (width, height) applies to all four cameras; by default it is read from the frame's
    ``image_2/<stem>.png`` beside ``calib/`` when there is one, else :data:`KITTI_IMAGE_SIZE`.
    """
    if not isinstance(calib, KittiObjectCalib):
        calib = read_kitti_object_calib(calib)
    if image_size is None:
        sibling = calib.path.parent.parent / "image_2" / (calib.path.stem + ".png")
        image_size = png_size(sibling) or KITTI_IMAGE_SIZE
    width, height = image_size
    cameras = {}
    for i, p in enumerate(calib.P):
        k, t = _intrinsics_of_projection(p, f"P{i}", calib.path)
        rect_from_camera = as_transform(np.eye(3), -t)
        model = CameraModel(f"cam{i}", width, height, k, np.zeros(0), RIG_FROM_RECT @ rect_from_camera)
        cameras[model.name] = CameraSpec(model, rate_hz=CAMERA_RATE_HZ)
    lidar = LidarSpec(
        "velodyne",
        rig_from_lidar=RIG_FROM_RECT @ calib.rect_from_velo,
        rate_hz=VELODYNE["rate_hz"],
        beams=VELODYNE["beams"],
        vertical_fov_deg=VELODYNE["vertical_fov_deg"],
        max_range_m=VELODYNE["max_range_m"],
    )
    return Rig(name=name or f"kitti-object-{calib.path.stem}", cameras=cameras, lidars={lidar.name: lidar})


# -- raw data ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True, eq=False)
class KittiRawCamera:
    """One camera's entries of calib_cam_to_cam.txt (``xx`` = 00..03), as written."""

    index: int
    size: tuple[int, int]
    K: np.ndarray
    D: np.ndarray
    R: np.ndarray
    T: np.ndarray
    size_rect: tuple[int, int]
    R_rect: np.ndarray
    P_rect: np.ndarray


@dataclass(frozen=True, eq=False)
class KittiRawCalib:
    """KITTI raw calibration: per-camera entries and ``cam00_from_velo`` (R, T of calib_velo_to_cam.txt)."""

    folder: Path
    cameras: dict[int, KittiRawCamera]
    velo_R: np.ndarray
    velo_T: np.ndarray
    extra: dict = field(default_factory=dict)

    @property
    def cam00_from_velo(self) -> np.ndarray:
        return as_transform(self.velo_R, self.velo_T)


_RAW_KEY = re.compile(r"^(S|K|D|R|T|S_rect|R_rect|P_rect)_(\d\d)$")


def _size(kv, key, path) -> tuple[int, int]:
    v = _values(kv, key, 2, path, "image width and height in pixels")
    if not all(x > 0 and x == int(x) for x in v):
        raise RigError(f"{path}: {key}: expected two positive whole numbers (width height), got {v.tolist()}")
    return int(v[0]), int(v[1])


def read_kitti_raw_calib(folder: str | Path) -> KittiRawCalib:
    """Parse ``calib_cam_to_cam.txt`` and ``calib_velo_to_cam.txt`` in ``folder`` (a KITTI raw date folder)."""
    folder = Path(folder)
    if not folder.is_dir():
        raise RigError(
            f"{folder}: folder not found (expected a KITTI raw calibration folder with calib_cam_to_cam.txt)"
        )
    c2c = folder / "calib_cam_to_cam.txt"
    kv = _read_kv(c2c, "KITTI raw calib_cam_to_cam")
    indices = sorted({int(m.group(2)) for k in kv if (m := _RAW_KEY.match(k))})
    if not indices:
        raise RigError(
            f"{c2c}: K_00: missing; expected K_xx, D_xx, R_xx, T_xx ... for each camera xx = 00..03"
        )
    cams = {}
    for i in indices:
        xx = f"{i:02d}"
        k = _values(kv, f"K_{xx}", 9, c2c, "3x3 camera matrix, row-major").reshape(3, 3)
        if not (
            k[0, 0] > 0 and k[1, 1] > 0 and k[2, 2] == 1 and k[1, 0] == 0 and k[2, 0] == 0 and k[2, 1] == 0
        ):
            raise RigError(
                f"{c2c}: K_{xx}: expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, got {k.tolist()}"
            )
        d = _values(kv, f"D_{xx}", 5, c2c, "distortion k1 k2 p1 p2 k3")
        r = _rotation(kv, f"R_{xx}", 9, c2c, "3x3 rotation camera xx from camera 00, row-major")
        t = _values(kv, f"T_{xx}", 3, c2c, "translation camera xx from camera 00, metres")
        r_rect = _rotation(kv, f"R_rect_{xx}", 9, c2c, "3x3 rectifying rotation, row-major")
        p_rect = _values(kv, f"P_rect_{xx}", 12, c2c, "3x4 rectified projection matrix, row-major").reshape(
            3, 4
        )
        _intrinsics_of_projection(p_rect, f"P_rect_{xx}", c2c)
        cams[i] = KittiRawCamera(
            i, _size(kv, f"S_{xx}", c2c), k, d, r, t, _size(kv, f"S_rect_{xx}", c2c), r_rect, p_rect
        )
    if 0 not in cams:
        raise RigError(
            f"{c2c}: K_00: missing; camera 00 is the reference of R_xx, T_xx and calib_velo_to_cam"
        )
    v2c = folder / "calib_velo_to_cam.txt"
    vkv = _read_kv(v2c, "KITTI raw calib_velo_to_cam (R, T)")
    vr = _rotation(vkv, "R", 9, v2c, "3x3 rotation camera 00 from velodyne, row-major")
    vt = _values(vkv, "T", 3, v2c, "translation camera 00 from velodyne, metres")
    return KittiRawCalib(folder, cams, vr, vt, {"calib_time": kv.get("calib_time", "").strip()})


def kitti_raw_rig(calib: KittiRawCalib | str | Path, rectified: bool = False, name: str | None = None) -> Rig:
    """A rig in the Velodyne frame with cameras ``cam0..cam3`` and the ``velodyne``.

    ``rectified=False``: the unrectified cameras (``K_xx``, distortion ``D_xx``, size ``S_xx``, pose from
    ``R_xx T_xx`` and the velodyne extrinsics). ``rectified=True``: the rectified cameras (``P_rect_xx``,
    ``R_rect_00``, size ``S_rect_xx``, no distortion), as KITTI's ``P_rect_xx R_rect_00 Tr_velo_to_cam``.
    """
    if not isinstance(calib, KittiRawCalib):
        calib = read_kitti_raw_calib(calib)
    cam00_from_velo = calib.cam00_from_velo
    rect00 = as_transform(calib.cameras[0].R_rect)
    cameras = {}
    for i, c in calib.cameras.items():
        if rectified:
            k, t = _intrinsics_of_projection(c.P_rect, f"P_rect_{i:02d}", calib.folder)
            cam_from_velo = as_transform(np.eye(3), t) @ rect00 @ cam00_from_velo
            size, dist = c.size_rect, np.zeros(0)
        else:
            k = c.K
            cam_from_velo = as_transform(c.R, c.T) @ cam00_from_velo
            size, dist = c.size, c.D
        cam_from_velo[:3, :3] = nearest_rotation(cam_from_velo[:3, :3])
        model = CameraModel(f"cam{i}", size[0], size[1], k, dist, invert(cam_from_velo))
        cameras[model.name] = CameraSpec(model, rate_hz=CAMERA_RATE_HZ)
    lidar = LidarSpec(
        "velodyne",
        rig_from_lidar=np.eye(4),
        rate_hz=VELODYNE["rate_hz"],
        beams=VELODYNE["beams"],
        vertical_fov_deg=VELODYNE["vertical_fov_deg"],
        max_range_m=VELODYNE["max_range_m"],
    )
    kind = "rectified" if rectified else "unrectified"
    return Rig(
        name=name or f"kitti-raw-{calib.folder.name}-{kind}", cameras=cameras, lidars={lidar.name: lidar}
    )
