"""ROS ``camera_info`` YAML and Kalibr ``camchain.yaml`` as rigs, both ways.

**ROS camera_info YAML** (what ``camera_calibration`` saves and ``camera_info_manager`` loads; one camera per file)::

    image_width: 640
    image_height: 480
    camera_name: front
    camera_matrix: {rows: 3, cols: 3, data: [fx, 0, cx, 0, fy, cy, 0, 0, 1]}
    distortion_model: plumb_bob            # or rational_polynomial (8), equidistant (fisheye, 4)
    distortion_coefficients: {rows: 1, cols: 5, data: [k1, k2, p1, p2, k3]}
    rectification_matrix: {rows: 3, cols: 3, data: [...]}
    projection_matrix: {rows: 3, cols: 4, data: [...]}

K and D describe the raw image and are what teleview reads; R and P (the rectified image) are written as the
identity and ``[K | 0]``. A file alone gives a one-camera rig; :func:`with_camera_info` puts its intrinsics into the
camera of the same name in an existing rig, keeping the rig's poses.

**Kalibr camchain** (``kalibr_calibrate_cameras``)::

    cam0:
      camera_model: pinhole                # intrinsics [fu, fv, pu, pv]
      intrinsics: [461.6, 460.2, 362.7, 246.0]
      distortion_model: radtan             # [k1, k2, r1, r2] = OpenCV's k1, k2, p1, p2; or equidistant, none
      distortion_coeffs: [-0.28, 0.07, 0.0009, 0.0001]
      resolution: [752, 480]
      rostopic: /cam0/image_raw
    cam1:
      T_cn_cnm1: 4x4 rows                  # camera 1 from camera 0 (each camera from the one before it)
      ...

Kalibr's camera frames are OpenCV's (x right, y down, z forward). The rig frame of an imported camchain (and of a
camera_info file) is camera 0's optical centre with the rig's axes (x forward along its optical axis, y left,
z up for a level camera), as for OpenCV stereo files. ``timeshift_cam_imu`` (``t_imu = t_cam + shift``), when given
for every camera, becomes each camera's ``clock_offset_ns`` (the IMU's clock taken as the rig clock). Only the
pinhole projection is read; ``omni``, ``ds`` and ``eucm`` cameras and the ``fov`` distortion are refused by name.
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from teleview.geometry import CAMERA_FROM_LIDAR_AXES, CameraModel, invert

from .model import CameraSpec, Rig, RigError

__all__ = [
    "read_camera_info",
    "camera_info_rig",
    "with_camera_info",
    "camera_info_yaml",
    "read_kalibr_rig",
    "kalibr_camchain_yaml",
    "yaml_kind",
]

_RIG_FROM_CAM0 = invert(CAMERA_FROM_LIDAR_AXES)


def _load(path: Path, text: str | None = None):
    from ruamel.yaml import YAML
    from ruamel.yaml.error import YAMLError

    if text is None:
        from teleview.files import FileError, read_text

        try:
            text = read_text(path, "a ROS camera_info or Kalibr camchain YAML file")
        except FileError as exc:
            raise RigError(str(exc)) from None
    try:
        data = YAML(typ="safe", pure=True).load(text)
    except YAMLError as exc:
        mark = getattr(exc, "problem_mark", None)
        where = f" (line {mark.line + 1})" if mark is not None else ""
        raise RigError(f"{path}: not valid YAML{where}: {getattr(exc, 'problem', None) or exc}") from None
    if not isinstance(data, dict):
        raise RigError(f"{path}: expected a YAML mapping at the top, got {type(data).__name__}")
    return data


def yaml_kind(text: str) -> str | None:
    """'camera-info', 'kalibr' or None (another YAML, e.g. OpenCV FileStorage) from a file's first 2 KB."""
    head = text.lstrip()
    if head.startswith("%YAML"):
        return None
    if "camera_matrix" in head and "image_width" in head and "distortion_coefficients" in head:
        return "camera-info"
    if any(line.rstrip() == "cam0:" for line in head.splitlines()) and "intrinsics" in head:
        return "kalibr"
    return None


def _numbers(where: str, value, n: int | None, what: str) -> np.ndarray:
    if not isinstance(value, list) or not all(
        isinstance(v, int | float) and not isinstance(v, bool) for v in value
    ):
        raise RigError(f"{where}: expected a list of numbers ({what}), got {value!r}"[:300])
    arr = np.array(value, np.float64)
    if n is not None and arr.size != n:
        raise RigError(f"{where}: expected {n} numbers ({what}), got {arr.size}")
    if not np.all(np.isfinite(arr)):
        raise RigError(f"{where}: expected finite numbers ({what})")
    return arr


def _int(where: str, value, what: str) -> int:
    if not isinstance(value, int) or isinstance(value, bool) or value <= 0:
        raise RigError(f"{where}: expected a positive integer ({what}), got {value!r}")
    return value


def _matrix(path: Path, data: dict, key: str, rows: int, cols: int | None, required: bool = True):
    where = f"{path}: {key}"
    node = data.get(key)
    if node is None:
        if required:
            raise RigError(f"{where}: missing (expected rows, cols and data)")
        return None
    if not isinstance(node, dict) or "data" not in node:
        raise RigError(f"{where}: expected a mapping with rows, cols and data")
    vals = _numbers(f"{where}.data", node["data"], None, "the matrix, row by row")
    r, c = node.get("rows", rows), node.get("cols", cols if cols is not None else vals.size)
    if r != rows or (cols is not None and c != cols) or vals.size != r * c:
        shape = f"{rows}x{cols}" if cols is not None else f"{rows}xN"
        raise RigError(f"{where}: expected a {shape} matrix, got rows {r}, cols {c} and {vals.size} numbers")
    return vals.reshape(r, c)


def _check_model(where: str, build):
    try:
        return build()
    except ValueError as exc:  # CameraModel's own checks
        raise RigError(f"{where}: {exc}") from None


# -- ROS camera_info ------------------------------------------------------------------------------------------
def read_camera_info(path: str | Path, name: str | None = None, *, text: str | None = None) -> CameraModel:
    """The camera of a ROS camera_info YAML file (pose: the identity in the camera's own frame). ``name`` defaults
    to the file's ``camera_name``, else its stem."""
    p = Path(path)
    data = _load(p, text)
    width = _int(f"{p}: image_width", data.get("image_width"), "pixels")
    height = _int(f"{p}: image_height", data.get("image_height"), "pixels")
    K = _matrix(p, data, "camera_matrix", 3, 3)
    D = _matrix(p, data, "distortion_coefficients", 1, None, required=False)
    d = D.ravel() if D is not None else np.zeros(0)
    model = str(data.get("distortion_model", "plumb_bob") or "plumb_bob").strip().lower()
    cam_name = name or str(data.get("camera_name") or "").strip() or p.stem
    where = f"{p}: camera {cam_name!r}"
    if model in ("equidistant", "fisheye", "kannala_brandt"):
        if d.size != 4:
            raise RigError(
                f"{p}: distortion_coefficients: the {model} model has 4 coefficients, got {d.size}"
            )
        return _check_model(where, lambda: CameraModel(cam_name, width, height, K, dist=d, model="fisheye"))
    if model not in ("plumb_bob", "rational_polynomial"):
        raise RigError(
            f"{p}: distortion_model: expected plumb_bob, rational_polynomial or equidistant, got {model!r}"
        )
    if d.size not in (0, 4, 5, 8, 12):
        raise RigError(f"{p}: distortion_coefficients: expected 0, 4, 5, 8 or 12 numbers, got {d.size}")
    return _check_model(where, lambda: CameraModel(cam_name, width, height, K, dist=d))


def camera_info_rig(path: str | Path, name: str | None = None, rate_hz: float = 25.0) -> Rig:
    """A one-camera rig from a ROS camera_info YAML file (the rig frame at the camera, module docstring)."""
    cam = read_camera_info(path, name)
    spec = CameraSpec(cam.with_pose(_RIG_FROM_CAM0), rate_hz=rate_hz)
    return Rig(name=Path(path).stem, cameras={cam.name: spec})


def with_camera_info(rig: Rig, paths, names: list[str] | None = None) -> Rig:
    """``rig`` with the intrinsics, distortion and image size of each camera_info file put into the camera of the
    same name (``names``, else each file's ``camera_name`` or stem); poses and timing stay the rig's."""
    import dataclasses

    cameras = dict(rig.cameras)
    for i, path in enumerate(paths):
        cam = read_camera_info(path, names[i] if names else None)
        if cam.name not in cameras:
            raise RigError(
                f"{path}: camera {cam.name!r} is not in the rig {rig.name!r} (it has {sorted(rig.cameras)}); "
                "name it with the file's camera_name"
            )
        old = cameras[cam.name]
        cameras[cam.name] = dataclasses.replace(old, model=cam.with_pose(old.rig_from_camera))
    return dataclasses.replace(rig, cameras=cameras)


def _num(v: float) -> str:
    v = float(v)
    return str(int(v)) if v.is_integer() and abs(v) < 1e15 else repr(v)


def _flow(values) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def camera_info_yaml(model: CameraModel, name: str | None = None) -> str:
    """The ROS camera_info YAML of one camera, laid out as ``camera_calibration_parsers`` writes it."""
    d = [float(v) for v in model.dist]
    if model.model == "fisheye":
        dist_model = "equidistant"
        d = (d + [0.0] * 4)[:4]
    elif len(d) > 8:
        raise RigError(
            f"camera {model.name!r}: {len(d)} distortion coefficients (thin prism); ROS camera_info has "
            "plumb_bob (5) and rational_polynomial (8) only"
        )
    elif len(d) > 5:
        dist_model = "rational_polynomial"
        d = (d + [0.0] * 8)[:8]
    else:
        dist_model = "plumb_bob"
        d = (d + [0.0] * 5)[:5]
    K = model.K
    P = np.zeros((3, 4))
    P[:, :3] = K

    def mat(key: str, rows: int, cols: int, values) -> str:
        return f"{key}:\n  rows: {rows}\n  cols: {cols}\n  data: {_flow(values)}\n"

    return (
        f"image_width: {model.width}\n"
        f"image_height: {model.height}\n"
        f"camera_name: {name or model.name}\n"
        + mat("camera_matrix", 3, 3, K.ravel())
        + f"distortion_model: {dist_model}\n"
        + mat("distortion_coefficients", 1, len(d), d)
        + mat("rectification_matrix", 3, 3, np.eye(3).ravel())
        + mat("projection_matrix", 3, 4, P.ravel())
    )


# -- Kalibr camchain ------------------------------------------------------------------------------------------
def _transform(where: str, value) -> np.ndarray:
    if not (isinstance(value, list) and len(value) == 4 and all(isinstance(r, list) for r in value)):
        raise RigError(f"{where}: expected a 4x4 matrix as four rows of four numbers")
    t = np.stack(
        [_numbers(f"{where} row {i + 1}", r, 4, "a row of the 4x4 matrix") for i, r in enumerate(value)]
    )
    if not np.allclose(t[3], [0, 0, 0, 1]):
        raise RigError(f"{where}: the last row must be [0, 0, 0, 1], got {t[3].tolist()}")
    rot = t[:3, :3]
    err = float(np.abs(rot @ rot.T - np.eye(3)).max())
    if err > 1e-3 or np.linalg.det(rot) < 0:
        raise RigError(f"{where}: not a rigid transform (rotation off orthonormal by {err:.2g}, or a mirror)")
    u, _s, vt = np.linalg.svd(rot)  # Kalibr prints 8 digits: make the rotation exactly orthonormal
    t[:3, :3] = u @ vt
    return t


def read_kalibr_rig(
    path: str | Path, *, names: list[str] | None = None, rate_hz: float = 25.0, text: str | None = None
) -> Rig:
    """The cameras of a Kalibr camchain YAML file as a rig (module docstring); ``names`` replace cam0, cam1, ..."""
    p = Path(path)
    data = _load(p, text)
    keys = [k for k in data if isinstance(k, str) and k.startswith("cam") and k[3:].isdigit()]
    keys.sort(key=lambda k: int(k[3:]))
    if not keys or keys != [f"cam{i}" for i in range(len(keys))]:
        raise RigError(f"{p}: expected cameras cam0, cam1, ... in order, got {sorted(map(str, data))}")
    if names is not None and len(names) != len(keys):
        raise RigError(f"{p}: {len(keys)} cameras but {len(names)} names given")
    shifts = [data[k].get("timeshift_cam_imu") if isinstance(data[k], dict) else None for k in keys]
    use_shift = all(isinstance(s, int | float) and math.isfinite(s) for s in shifts)
    cameras: dict[str, CameraSpec] = {}
    rig_from_prev = None
    for i, key in enumerate(keys):
        node = data[key]
        where = f"{p}: {key}"
        if not isinstance(node, dict):
            raise RigError(f"{where}: expected a mapping of the camera's fields")
        proj = node.get("camera_model", "pinhole")
        if proj != "pinhole":
            raise RigError(
                f"{where}.camera_model: {proj!r}; teleview reads Kalibr's pinhole cameras only (omni, ds and eucm "
                "have no OpenCV model)"
            )
        fu, fv, pu, pv = _numbers(f"{where}.intrinsics", node.get("intrinsics"), 4, "fu, fv, pu, pv")
        res = node.get("resolution")
        if not (isinstance(res, list) and len(res) == 2):
            raise RigError(f"{where}.resolution: expected [width, height], got {res!r}")
        width = _int(f"{where}.resolution", res[0], "width in pixels")
        height = _int(f"{where}.resolution", res[1], "height in pixels")
        dmodel = node.get("distortion_model", "none")
        coeffs = node.get("distortion_coeffs", [])
        K = np.array([[fu, 0, pu], [0, fv, pv], [0, 0, 1]])
        if dmodel == "radtan":
            dist, lens = _numbers(f"{where}.distortion_coeffs", coeffs, 4, "k1, k2, r1, r2"), "pinhole"
        elif dmodel == "equidistant":
            dist, lens = _numbers(f"{where}.distortion_coeffs", coeffs, 4, "k1, k2, k3, k4"), "fisheye"
        elif dmodel == "none":
            dist, lens = np.zeros(0), "pinhole"
        else:
            raise RigError(f"{where}.distortion_model: expected radtan, equidistant or none, got {dmodel!r}")
        if i == 0:
            rig_from_cam = _RIG_FROM_CAM0
        else:
            if "T_cn_cnm1" not in node:
                raise RigError(f"{where}.T_cn_cnm1: missing (camera {i} from camera {i - 1})")
            rig_from_cam = rig_from_prev @ invert(_transform(f"{where}.T_cn_cnm1", node["T_cn_cnm1"]))
        rig_from_prev = rig_from_cam
        name = names[i] if names else key
        model = _check_model(
            f"{where} (camera {name!r})",
            lambda n=name, k=K, d=dist, m=lens, w=width, h=height, t=rig_from_cam: CameraModel(
                n, w, h, k, dist=d, model=m, world_from_camera=t
            ),
        )
        offset = round(shifts[i] * 1e9) if use_shift else 0
        try:
            cameras[name] = CameraSpec(model, rate_hz=rate_hz, clock_offset_ns=offset)
        except RigError as exc:
            raise RigError(f"{where}: {exc}") from None
    return Rig(name=p.stem, cameras=cameras)


def kalibr_camchain_yaml(rig: Rig, cameras: list[str] | None = None) -> str:
    """The rig's cameras (``cameras``, default all, in the rig's order) as a Kalibr camchain: cam0, cam1, ... with
    ``T_cn_cnm1`` from each camera's pose and the one before it, ``rostopic`` ``/<name>/image_raw``."""
    names = list(rig.cameras) if cameras is None else list(cameras)
    if not names:
        raise RigError(f"rig {rig.name!r} has no cameras to write")
    out, prev = [], None
    for i, name in enumerate(names):
        cam = rig.camera(name)
        d = [float(v) for v in cam.dist]
        if cam.model == "fisheye":
            dmodel, d = "equidistant", (d + [0.0] * 4)[:4]
        elif not any(d):
            dmodel, d = "none", []
        elif len(d) <= 5 and (len(d) < 5 or d[4] == 0.0):
            dmodel, d = "radtan", d[:4]
        else:
            raise RigError(
                f"camera {name!r}: distortion {d} has terms beyond k1, k2, p1, p2; Kalibr's radtan has only those"
            )
        lines = [
            f"cam{i}:",
            "  camera_model: pinhole",
            f"  intrinsics: {_flow([cam.fx, cam.fy, cam.cx, cam.cy])}",
            f"  distortion_model: {dmodel}",
            f"  distortion_coeffs: {_flow(d)}",
        ]
        if prev is not None:
            cn_from_cnm1 = cam.camera_from_world @ prev.world_from_camera
            lines.append("  T_cn_cnm1:")
            lines += [f"  - {_flow(row)}" for row in cn_from_cnm1]
        lines += [f"  rostopic: /{name}/image_raw", f"  resolution: {_flow([cam.width, cam.height])}"]
        out.append("\n".join(lines))
        prev = cam
    return "\n".join(out) + "\n"
