"""OpenCV FileStorage (YAML or XML) calibration files as rigs, read with ``cv2.FileStorage`` itself.

A stereo calibration as OpenCV's samples and ``cv2.stereoCalibrate`` users write it: camera matrices ``M1``/``M2``
(or ``K1``/``K2``, ``cameraMatrix1``/``cameraMatrix2``), distortion ``D1``/``D2`` (or ``distCoeffs1``/``2``, OpenCV
order), ``R``/``T`` (camera 2 from camera 1: ``x2 = R x1 + T``), optional ``E``/``F``, and ``image_width``/
``image_height``. A single-camera file (``camera_matrix``, ``distortion_coefficients``, as OpenCV's calibration
sample writes) gives a one-camera rig.

The rig frame is camera 1's optical centre with the lidar-style axes (x forward along the optical axis, y left,
z up for a level camera). ``T`` is in the unit the calibration target was measured in: ``translation_scale``
converts it to metres (0.001 for a board measured in millimetres).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from teleview.geometry import (
    CAMERA_FROM_LIDAR_AXES,
    CameraModel,
    as_transform,
    invert,
    is_rigid,
    rotation_error,
)

from .model import CameraSpec, Rig, RigError

__all__ = ["read_opencv_rig", "OPENCV_SUFFIXES"]

OPENCV_SUFFIXES = (".yaml", ".yml", ".xml")
_RIG_FROM_CAM1 = invert(CAMERA_FROM_LIDAR_AXES)
_K_NAMES = {1: ("M1", "K1", "cameraMatrix1"), 2: ("M2", "K2", "cameraMatrix2")}
_D_NAMES = {1: ("D1", "distCoeffs1"), 2: ("D2", "distCoeffs2")}
_DIST_LENGTHS = (4, 5, 8, 12, 14)


class _Node:
    def __init__(self, fs, path: Path) -> None:
        self.fs = fs
        self.path = path

    def first(self, names: tuple[str, ...]):
        for n in names:
            node = self.fs.getNode(n)
            if not node.isNone():
                return n, node
        return None, None

    def numbers(self, name: str, node, expected: str) -> np.ndarray:
        """A node's numbers: an opencv-matrix, a sequence of numbers, or a single number."""
        where = f"{self.path}: {name}"
        if node.isString():
            raise RigError(f"{where}: expected {expected}, got the string {node.string()!r}")
        try:
            if node.isMap():
                if node.getNode("data").isNone():
                    raise RigError(
                        f"{where}: expected {expected} (an opencv-matrix with rows, cols, dt, data)"
                    )
                mat = node.mat()
                if mat is None:
                    raise RigError(f"{where}: expected {expected}; its data could not be read as numbers")
                return np.asarray(mat, dtype=np.float64)
            if node.isSeq():
                vals = []
                for i in range(node.size()):
                    item = node.at(i)
                    if not (item.isInt() or item.isReal()):
                        raise RigError(f"{where}: item {i + 1} is not a number; expected {expected}")
                    vals.append(item.real())
                return np.array(vals, dtype=np.float64)
            if node.isInt() or node.isReal():
                return np.array([node.real()], dtype=np.float64)
        except RigError:
            raise
        except Exception as exc:  # cv2.error on malformed matrices
            raise RigError(f"{where}: expected {expected}; OpenCV could not read it ({exc})") from None
        raise RigError(f"{where}: expected {expected}")

    def matrix(self, names: tuple[str, ...], shape: tuple[int, int], what: str, required: bool = True):
        name, node = self.first(names)
        expected = f"a {shape[0]}x{shape[1]} matrix ({what})"
        if node is None:
            if required:
                raise RigError(f"{self.path}: {names[0]}: missing; expected {expected}")
            return None, None
        m = self.numbers(name, node, expected)
        if m.size != shape[0] * shape[1]:
            raise RigError(
                f"{self.path}: {name}: expected {expected}, got {m.size} values (shape {list(m.shape)})"
            )
        m = m.reshape(shape)
        if not np.all(np.isfinite(m)):
            raise RigError(f"{self.path}: {name}: expected finite numbers ({what})")
        return name, m

    def integer(self, name: str) -> int | None:
        node = self.fs.getNode(name)
        if node.isNone():
            return None
        if not node.isInt():
            shown = node.string() if node.isString() else node.real()
            raise RigError(f"{self.path}: {name}: expected a positive integer (pixels), got {shown!r}")
        v = int(node.real())
        if v <= 0:
            raise RigError(f"{self.path}: {name}: expected a positive integer (pixels), got {v}")
        return v


def _open(path: Path):
    import cv2

    if path.is_dir():
        raise RigError(f"{path}: is a folder, expected an OpenCV FileStorage file (.yaml, .yml or .xml)")
    if not path.is_file():
        raise RigError(f"{path}: file not found (expected an OpenCV FileStorage calibration file)")
    head = path.read_bytes()[:4096]
    if not head.strip():
        raise RigError(
            f"{path}: empty file (expected an OpenCV FileStorage calibration with M1, D1, M2, D2, R, T)"
        )
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except Exception as exc:  # cv2 raises cv2.error or SystemError on unparsable files
        cause = exc.__cause__ or exc
        msg = str(cause).strip().splitlines()[-1] if str(cause).strip() else type(cause).__name__
        raise RigError(f"{path}: not a valid OpenCV FileStorage YAML/XML file ({msg})") from None
    if not fs.isOpened():
        raise RigError(
            f"{path}: OpenCV FileStorage could not open it (expected YAML or XML as cv2.FileStorage writes)"
        )
    return fs


def _camera(rd: _Node, index: int, names, name: str, size, pose, single: bool = False) -> CameraSpec:
    k_names = ("camera_matrix", "cameraMatrix", "K") if single else names[0]
    d_names = ("distortion_coefficients", "distCoeffs", "D") if single else names[1]
    k_field, k = rd.matrix(
        k_names, (3, 3), f"camera {index} intrinsics [[fx, s, cx], [0, fy, cy], [0, 0, 1]]"
    )
    if not (k[1, 0] == 0 and k[2, 0] == 0 and k[2, 1] == 0 and k[2, 2] == 1 and k[0, 0] > 0 and k[1, 1] > 0):
        raise RigError(
            f"{rd.path}: {k_field}: expected a camera matrix [[fx, s, cx], [0, fy, cy], [0, 0, 1]] with fx, fy > 0, "
            f"got {k.tolist()}"
        )
    d_field, node = rd.first(d_names)
    if node is None:
        raise RigError(
            f"{rd.path}: {d_names[0]}: missing; expected camera {index} distortion coefficients "
            "(OpenCV order k1 k2 p1 p2 [k3 ...])"
        )
    d = rd.numbers(d_field, node, "distortion coefficients (OpenCV order)").reshape(-1)
    if d.size not in _DIST_LENGTHS:
        raise RigError(
            f"{rd.path}: {d_field}: expected 4, 5, 8, 12 or 14 distortion coefficients "
            f"(OpenCV order k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]]), got {d.size}"
        )
    try:
        model = CameraModel(name, size[0], size[1], k, d, pose)
    except ValueError as exc:
        raise RigError(f"{rd.path}: {d_field}: {exc}") from None
    return CameraSpec(model)


def read_opencv_rig(
    path: str | Path,
    names: tuple[str, str] = ("cam1", "cam2"),
    translation_scale: float = 1.0,
    image_size: tuple[int, int] | None = None,
    name: str | None = None,
) -> Rig:
    """A rig from an OpenCV FileStorage stereo (or single-camera) calibration file; see the module docstring.

    ``image_size`` (width, height) is used when the file has no ``image_width``/``image_height``.
    """
    path = Path(path)
    fs = _open(path)
    try:
        rd = _Node(fs, path)
        width, height = rd.integer("image_width"), rd.integer("image_height")
        if width is None or height is None:
            if image_size is None:
                missing = "image_width" if width is None else "image_height"
                raise RigError(
                    f"{path}: {missing}: missing; expected the image size in pixels (image_width, image_height), "
                    "or pass image_size=(width, height)"
                )
            width, height = image_size
        size = (width, height)
        single = (
            all(rd.first(_K_NAMES[i])[1] is None for i in (1, 2))
            and rd.first(("camera_matrix",))[1] is not None
        )
        rig_name = name or path.stem
        if single:
            cam = _camera(rd, 1, None, names[0], size, _RIG_FROM_CAM1, single=True)
            return Rig(name=rig_name, cameras={cam.name: cam})
        cam1 = _camera(rd, 1, (_K_NAMES[1], _D_NAMES[1]), names[0], size, _RIG_FROM_CAM1)
        _, r = rd.matrix(("R",), (3, 3), "rotation camera 2 from camera 1")
        if not is_rigid(as_transform(r)):
            raise RigError(
                f"{path}: R: expected a rotation (orthonormal, det +1, to 1e-6); {rotation_error(r)}"
            )
        _, t = rd.matrix(("T",), (3, 1), "translation camera 2 from camera 1")
        for extra in ("E", "F"):
            rd.matrix(
                (extra,), (3, 3), "essential matrix" if extra == "E" else "fundamental matrix", required=False
            )
        cam2_from_cam1 = as_transform(r, t.reshape(3) * float(translation_scale))
        cam2 = _camera(
            rd, 2, (_K_NAMES[2], _D_NAMES[2]), names[1], size, _RIG_FROM_CAM1 @ invert(cam2_from_cam1)
        )
        return Rig(name=rig_name, cameras={cam1.name: cam1, cam2.name: cam2})
    finally:
        fs.release()
