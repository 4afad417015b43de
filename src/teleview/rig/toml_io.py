"""The ``rig.toml`` format: a human-readable description of a :class:`~teleview.rig.Rig` (docs/rig-format.md).

``rig_to_toml`` writes every float with Python's ``repr`` and every pose as a 3x3 rotation matrix, so
``rig_from_toml(rig_to_toml(rig))`` gives back the same float64 values bit for bit. The reader also takes a
rotation as a rotation vector (radians) or as roll/pitch/yaw (degrees), and rejects unknown keys (a misspelled
option is an error, never silently ignored). Every error is a :class:`RigError` naming the file, the field and
what was expected.
"""

from __future__ import annotations

import json
import math
import tomllib
from pathlib import Path

import numpy as np

from teleview.fields import hint, unknown
from teleview.geometry import (
    FISHEYE,
    PINHOLE,
    CameraModel,
    as_transform,
    is_rigid,
    rotation_error,
    rotation_from_rpy_deg,
    rotation_from_rvec,
    rpy_deg_from_rotation,
)

from .model import (
    MAX_IMAGE_SIDE_PX,
    MAX_LIDAR_BEAMS,
    MAX_LIDAR_COLUMNS,
    MAX_TRANSLATION_M,
    Box,
    CameraSpec,
    LidarSpec,
    Rig,
    RigError,
)

__all__ = [
    "FORMAT",
    "VERSION",
    "rig_to_toml",
    "rig_from_toml",
    "save_rig",
    "read_rig_toml",
    "rotation_from_rpy_deg",
    "rpy_deg_from_rotation",
]

FORMAT = "teleview-rig"
VERSION = 1

#: distortion model names in the file and the camera model each selects
DISTORTION_MODELS = {"opencv": PINHOLE, "opencv_fisheye": FISHEYE}
_MODEL_NAMES = {v: k for k, v in DISTORTION_MODELS.items()}
_PINHOLE_LENGTHS = (0, 4, 5, 8, 12)

_TOP_KEYS = {"format", "version", "name", "cameras", "lidars", "occluders"}
_CAMERA_KEYS = {
    "width",
    "height",
    "fx",
    "fy",
    "cx",
    "cy",
    "skew",
    "distortion_model",
    "distortion",
    "rate_hz",
    "clock_offset_ns",
    "line_time_ns",
    "rig_from_camera",
}
_LIDAR_KEYS = {
    "rate_hz",
    "clock_offset_ns",
    "beams",
    "columns",
    "vertical_fov_deg",
    "max_range_m",
    "rig_from_lidar",
}
_BOX_KEYS = {"size_m", "rig_from_box"}
_ROTATION_KEYS = ("rotation_matrix", "rotation_rvec_rad", "rotation_rpy_deg")
_POSE_KEYS = {"translation_m", *_ROTATION_KEYS}


# -- writing -------------------------------------------------------------------------------------------------------
def _num(x: float) -> str:
    v = float(x)
    if math.isnan(v):
        return "nan"
    if math.isinf(v):
        return "inf" if v > 0 else "-inf"
    return repr(v)


def _vec(values) -> str:
    return "[" + ", ".join(_num(v) for v in values) + "]"


def _key(name: str) -> str:
    if name and all(c.isalnum() or c in "-_" for c in name) and name.isascii():
        return name
    return json.dumps(name)


def _pose_lines(table: str, transform: np.ndarray, what: str) -> list[str]:
    t = np.asarray(transform, dtype=np.float64)
    if not np.array_equal(t[3], [0.0, 0.0, 0.0, 1.0]):
        raise RigError(
            f"{what}: last row of the 4x4 transform must be [0 0 0 1] to be written, got {t[3].tolist()}"
        )
    r = t[:3, :3]
    return [
        f"[{table}]",
        f"translation_m = {_vec(t[:3, 3])}",
        "rotation_matrix = [",
        *(f"    {_vec(row)}," for row in r),
        "]",
    ]


def rig_to_toml(rig: Rig) -> str:
    """The rig as ``rig.toml`` text. Floats are written with ``repr``, so reading it back is exact."""
    out = [
        "# teleview rig description (docs/rig-format.md). Units: metres, degrees where named _deg, ns where _ns.",
        "# Poses are target_from_source: rig_from_camera maps camera-frame points (x right, y down, z forward)",
        "# into the rig frame (z up); rig_from_lidar maps lidar-frame points (x forward, y left, z up).",
        f'format = "{FORMAT}"',
        f"version = {VERSION}",
        f"name = {json.dumps(rig.name)}",
    ]
    for name, spec in rig.cameras.items():
        cam = spec.model
        k = cam.K
        where = f"camera {name!r}"
        if not (k[1, 0] == 0 and k[2, 0] == 0 and k[2, 1] == 0 and k[2, 2] == 1):
            raise RigError(
                f"{where}: K must be [[fx, skew, cx], [0, fy, cy], [0, 0, 1]] to be written, got {k.tolist()}"
            )
        table = f"cameras.{_key(name)}"
        out += [
            "",
            f"[{table}]",
            f"width = {cam.width}",
            f"height = {cam.height}",
            f"fx = {_num(k[0, 0])}",
            f"fy = {_num(k[1, 1])}",
            f"cx = {_num(k[0, 2])}",
            f"cy = {_num(k[1, 2])}",
        ]
        if k[0, 1] != 0:
            out.append(f"skew = {_num(k[0, 1])}")
        out += [
            f'distortion_model = "{_MODEL_NAMES[cam.model]}"',
            f"distortion = {_vec(cam.dist)}",
            f"rate_hz = {_num(spec.rate_hz)}",
            f"clock_offset_ns = {int(spec.clock_offset_ns)}",
            f"line_time_ns = {_num(spec.line_time_ns)}",
            "",
            *_pose_lines(f"{table}.rig_from_camera", cam.world_from_camera, where),
        ]
    for name, lidar in rig.lidars.items():
        table = f"lidars.{_key(name)}"
        out += [
            "",
            f"[{table}]",
            f"rate_hz = {_num(lidar.rate_hz)}",
            f"clock_offset_ns = {int(lidar.clock_offset_ns)}",
        ]
        if lidar.beams is not None:
            out.append(f"beams = {int(lidar.beams)}")
        if lidar.columns is not None:
            out.append(f"columns = {int(lidar.columns)}")
        if lidar.vertical_fov_deg is not None:
            out.append(f"vertical_fov_deg = {_vec(lidar.vertical_fov_deg)}")
        if lidar.max_range_m is not None:
            out.append(f"max_range_m = {_num(lidar.max_range_m)}")
        out += ["", *_pose_lines(f"{table}.rig_from_lidar", lidar.rig_from_lidar, f"lidar {name!r}")]
    for name, box in rig.occluders.items():
        table = f"occluders.{_key(name)}"
        out += ["", f"[{table}]", f"size_m = {_vec(box.size_m)}", ""]
        out += _pose_lines(f"{table}.rig_from_box", box.rig_from_box, f"occluder {name!r}")
    return "\n".join(out) + "\n"


def save_rig(rig: Rig, path: str | Path) -> Path:
    """Write ``rig`` as rig.toml to ``path`` (parent folders must exist); returns the path. The file is written
    under a temporary name and renamed when complete, so an existing rig is replaced only by a whole one."""
    from teleview.files import write_text

    return write_text(path, rig_to_toml(rig))


# -- reading -------------------------------------------------------------------------------------------------------
class _Reader:
    """Typed field access on the parsed TOML with error messages naming the file and the dotted field."""

    def __init__(self, source: str) -> None:
        self.source = source

    def fail(self, field: str, expected: str, got=None) -> RigError:
        tail = "" if got is None else f", got {got!r}"
        return RigError(f"{self.source}: {field}: expected {expected}{tail}")

    def check_keys(self, table: dict, allowed: set[str], where: str) -> None:
        for key in unknown(table, allowed):
            label = f"[{where}]" if where else "the top level"
            raise RigError(
                f"{self.source}: {where + '.' if where else ''}{key}: unknown key in {label} ({hint(key, allowed)})"
            )

    def table(self, parent: dict, key: str, where: str, required: bool = True) -> dict | None:
        field = f"{where}.{key}" if where else key
        if key not in parent:
            if required:
                raise self.fail(field, "a table (section [" + field + "])" + ", which is missing")
            return None
        val = parent[key]
        if not isinstance(val, dict):
            raise self.fail(field, "a table", val)
        return val

    def number(self, table: dict, key: str, where: str, default=None, positive=False, nonneg=False) -> float:
        field = f"{where}.{key}"
        if key not in table:
            if default is None:
                raise self.fail(field, "a number, which is missing")
            return default
        val = table[key]
        if isinstance(val, bool) or not isinstance(val, int | float):
            raise self.fail(field, "a number", val)
        v = float(val)
        if not math.isfinite(v):
            raise self.fail(field, "a finite number", val)
        if positive and not v > 0:
            raise self.fail(field, "a positive number", val)
        if nonneg and v < 0:
            raise self.fail(field, "a number >= 0", val)
        return v

    def integer(
        self, table: dict, key: str, where: str, default=None, positive=False, required=False, maximum=None
    ):
        field = f"{where}.{key}"
        if key not in table:
            if required:
                raise self.fail(field, "an integer, which is missing")
            return default
        val = table[key]
        if isinstance(val, bool) or not isinstance(val, int):
            raise self.fail(field, "an integer", val)
        if positive and val <= 0:
            raise self.fail(field, "a positive integer", val)
        if maximum is not None and val > maximum:
            raise self.fail(field, f"an integer up to {maximum}", val)
        return int(val)

    def vector(self, table: dict, key: str, where: str, length=None, required=True) -> np.ndarray | None:
        field = f"{where}.{key}"
        if key not in table:
            if required:
                n = "" if length is None else f"{length} "
                raise self.fail(field, f"a list of {n}numbers, which is missing")
            return None
        val = table[key]
        if not isinstance(val, list):
            raise self.fail(field, "a list of numbers", val)
        for i, x in enumerate(val):
            if isinstance(x, bool) or not isinstance(x, int | float):
                raise self.fail(f"{field}[{i}]", "a number", x)
            if not math.isfinite(float(x)):
                raise self.fail(f"{field}[{i}]", "a finite number", x)
        if length is not None and len(val) != length:
            raise self.fail(field, f"{length} numbers, got {len(val)}")
        return np.array([float(x) for x in val], dtype=np.float64)

    def matrix3(self, table: dict, key: str, where: str) -> np.ndarray:
        field = f"{where}.{key}"
        val = table[key]
        if not (isinstance(val, list) and len(val) == 3 and all(isinstance(r, list) for r in val)):
            raise self.fail(
                field, "three rows of three numbers ([[r00, r01, r02], [r10, ...], [r20, ...]])", val
            )
        rows = [self.vector({key: row}, key, where, length=3) for row in val]
        return np.stack(rows)

    def pose(self, parent: dict, key: str, where: str) -> np.ndarray:
        field = f"{where}.{key}"
        table = self.table(parent, key, where)
        self.check_keys(table, _POSE_KEYS, field)
        translation = self.vector(table, "translation_m", field, length=3)
        if not (
            np.abs(translation).max() < MAX_TRANSLATION_M
            and float(np.linalg.norm(translation)) < MAX_TRANSLATION_M
        ):
            raise self.fail(
                f"{field}.translation_m",
                f"a position within {MAX_TRANSLATION_M:g} m of the rig origin",
                translation.tolist(),
            )
        given = [k for k in _ROTATION_KEYS if k in table]
        if len(given) != 1:
            raise self.fail(
                field,
                "exactly one rotation: rotation_matrix (3x3), rotation_rvec_rad (3) or rotation_rpy_deg "
                f"(roll, pitch, yaw), got {len(given)}" + (f" ({', '.join(given)})" if given else ""),
            )
        kind = given[0]
        if kind == "rotation_matrix":
            rotation = self.matrix3(table, kind, field)
            t = as_transform(rotation, translation)
            if not is_rigid(t):
                raise self.fail(
                    f"{field}.{kind}",
                    f"a rotation matrix (orthonormal, det +1, to 1e-6); {rotation_error(rotation)}",
                )
        elif kind == "rotation_rvec_rad":
            rotation = rotation_from_rvec(self.vector(table, kind, field, length=3))
        else:
            rotation = rotation_from_rpy_deg(*self.vector(table, kind, field, length=3))
        return as_transform(rotation, translation)


def _camera(rd: _Reader, name: str, tab: dict, where: str) -> CameraSpec:
    if not isinstance(tab, dict):
        raise rd.fail(where, "a table", tab)
    rd.check_keys(tab, _CAMERA_KEYS, where)
    width = rd.integer(tab, "width", where, positive=True, required=True, maximum=MAX_IMAGE_SIDE_PX)
    height = rd.integer(tab, "height", where, positive=True, required=True, maximum=MAX_IMAGE_SIDE_PX)
    fx = rd.number(tab, "fx", where, positive=True)
    fy = rd.number(tab, "fy", where, positive=True)
    cx = rd.number(tab, "cx", where)
    cy = rd.number(tab, "cy", where)
    for key, v, side in (("cx", cx, width), ("cy", cy, height)):
        if not -0.5 <= v <= side - 0.5:
            raise rd.fail(
                f"{where}.{key}",
                f"a principal point inside the image (-0.5 to {side - 0.5:g} px for a {width}x{height} image)",
                tab[key],
            )
    skew = rd.number(tab, "skew", where, default=0.0)
    model_name = tab.get("distortion_model", "opencv")
    if not isinstance(model_name, str) or model_name not in DISTORTION_MODELS:
        raise rd.fail(
            f"{where}.distortion_model", f"one of {', '.join(repr(m) for m in DISTORTION_MODELS)}", model_name
        )
    model = DISTORTION_MODELS[model_name]
    dist = rd.vector(tab, "distortion", where, required=False)
    dist = np.zeros(0) if dist is None else dist
    allowed = _PINHOLE_LENGTHS if model == PINHOLE else (0, 4)
    if dist.size not in allowed:
        order = "k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4]]]" if model == PINHOLE else "k1 k2 k3 k4"
        raise rd.fail(
            f"{where}.distortion",
            f"{' or '.join(str(n) for n in allowed)} coefficients for distortion_model {model_name!r} "
            f"(OpenCV order {order}), got {dist.size}",
        )
    pose = rd.pose(tab, "rig_from_camera", where)
    if not is_rigid(pose):
        raise rd.fail(f"{where}.rig_from_camera", "a rigid transform")
    k = np.array([[fx, skew, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])
    try:
        cam = CameraModel(name, width, height, k, dist, pose, model)
    except ValueError as exc:
        raise RigError(f"{rd.source}: {where}: {exc}") from None
    rate_hz = rd.number(tab, "rate_hz", where, default=25.0, positive=True)
    clock_offset_ns = rd.integer(tab, "clock_offset_ns", where, default=0)
    line_time_ns = rd.number(tab, "line_time_ns", where, default=0.0, nonneg=True)
    try:
        return CameraSpec(cam, rate_hz=rate_hz, clock_offset_ns=clock_offset_ns, line_time_ns=line_time_ns)
    except RigError as exc:
        raise RigError(f"{rd.source}: {where}: {str(exc).split(': ', 1)[-1]}") from None


def _lidar(rd: _Reader, name: str, tab: dict, where: str) -> LidarSpec:
    if not isinstance(tab, dict):
        raise rd.fail(where, "a table", tab)
    rd.check_keys(tab, _LIDAR_KEYS, where)
    fov = rd.vector(tab, "vertical_fov_deg", where, length=2, required=False)
    if fov is not None and not fov[0] < fov[1]:
        raise rd.fail(
            f"{where}.vertical_fov_deg",
            "[lowest, highest] beam elevation with lowest < highest",
            fov.tolist(),
        )
    max_range = rd.number(tab, "max_range_m", where, default=-1.0)
    if "max_range_m" in tab and not max_range > 0:
        raise rd.fail(f"{where}.max_range_m", "a positive number", tab["max_range_m"])
    if fov is not None and not (-90 <= fov[0] and fov[1] <= 90):
        raise rd.fail(f"{where}.vertical_fov_deg", "beam elevations within [-90, 90] degrees", fov.tolist())
    fields = dict(
        rig_from_lidar=rd.pose(tab, "rig_from_lidar", where),
        rate_hz=rd.number(tab, "rate_hz", where, default=10.0, positive=True),
        clock_offset_ns=rd.integer(tab, "clock_offset_ns", where, default=0),
        beams=rd.integer(tab, "beams", where, positive=True, maximum=MAX_LIDAR_BEAMS),
        columns=rd.integer(tab, "columns", where, positive=True, maximum=MAX_LIDAR_COLUMNS),
        vertical_fov_deg=None if fov is None else (float(fov[0]), float(fov[1])),
        max_range_m=max_range if "max_range_m" in tab else None,
    )
    try:
        return LidarSpec(name, **fields)
    except RigError as exc:
        raise RigError(f"{rd.source}: {where}: {str(exc).split(': ', 1)[-1]}") from None


def _box(rd: _Reader, name: str, tab: dict, where: str) -> Box:
    if not isinstance(tab, dict):
        raise rd.fail(where, "a table", tab)
    rd.check_keys(tab, _BOX_KEYS, where)
    size = rd.vector(tab, "size_m", where, length=3)
    if not np.all(size > 0):
        raise rd.fail(f"{where}.size_m", "three positive lengths in metres", size.tolist())
    pose = rd.pose(tab, "rig_from_box", where)
    try:
        return Box(name, pose, tuple(float(s) for s in size))
    except RigError as exc:
        raise RigError(f"{rd.source}: {where}: {str(exc).split(': ', 1)[-1]}") from None


def rig_from_toml(text: str, source: str = "<string>") -> Rig:
    """Parse rig.toml text; ``source`` names the file in error messages."""
    if not text.strip():
        raise RigError(
            f'{source}: empty file: expected a rig description (format = "{FORMAT}", [cameras.NAME] ...)'
        )
    try:
        data = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise RigError(f"{source}: not valid TOML: {exc}") from None
    rd = _Reader(source)
    rd.check_keys(data, _TOP_KEYS, "")
    if "format" not in data:
        raise rd.fail("format", f'format = "{FORMAT}" (the first line of a rig.toml), which is missing')
    if data["format"] != FORMAT:
        raise rd.fail("format", f'"{FORMAT}" (the first line of a rig.toml)', data["format"])
    if "version" not in data:
        raise rd.fail("version", f"version = {VERSION}, which is missing")
    if data["version"] != VERSION:
        raise rd.fail("version", f"{VERSION} (the only version this teleview reads)", data["version"])
    name = data.get("name", "rig")
    if not isinstance(name, str):
        raise rd.fail("name", "a string", name)
    sections = {}
    for section in ("cameras", "lidars", "occluders"):
        sections[section] = rd.table(data, section, "", required=False) or {}
    if not sections["cameras"] and not sections["lidars"]:
        raise rd.fail("cameras", "at least one [cameras.NAME] or [lidars.NAME] section, found none")
    cameras = {n: _camera(rd, n, t, f"cameras.{n}") for n, t in sections["cameras"].items()}
    lidars = {n: _lidar(rd, n, t, f"lidars.{n}") for n, t in sections["lidars"].items()}
    occluders = {n: _box(rd, n, t, f"occluders.{n}") for n, t in sections["occluders"].items()}
    try:
        return Rig(name=name, cameras=cameras, lidars=lidars, occluders=occluders)
    except RigError as exc:
        raise RigError(f"{source}: {exc}") from None


def read_rig_toml(path: str | Path) -> Rig:
    """Read a rig.toml file (errors name the file)."""
    p = Path(path)
    if not p.is_file():
        raise RigError(f"{p}: file not found (expected a rig.toml file)")
    try:
        text = p.read_text(encoding="utf-8")
    except UnicodeDecodeError as exc:
        raise RigError(
            f"{p}: not UTF-8 text ({exc.reason} at byte {exc.start}); expected a rig.toml file"
        ) from None
    return rig_from_toml(text, source=str(p))
