"""The rig: named cameras and lidars with calibration and timing, in the rig (machine base) frame, z up.

A camera's ``CameraModel.world_from_camera`` is its ``rig_from_camera``: the rig frame is the world of a rig.
Times are integer nanoseconds on the rig's capture clock; ``clock_offset_ns`` is what a sensor's own clock must
have added to read rig time (``rig_ns = sensor_ns + clock_offset_ns``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field

import numpy as np

from teleview.errors import UserError
from teleview.geometry import CameraModel, invert, is_rigid

__all__ = [
    "CameraSpec",
    "LidarSpec",
    "Box",
    "Rig",
    "RigError",
    "MAX_IMAGE_SIDE_PX",
    "MAX_TRANSLATION_M",
    "MAX_LIDAR_BEAMS",
    "MAX_LIDAR_COLUMNS",
    "MAX_RATE_HZ",
]

#: largest image width or height a rig may have (pixels): 16K, beyond any camera teleview drives
MAX_IMAGE_SIDE_PX = 16384
#: largest distance of a sensor or box from the rig origin (metres); a rig is one machine
MAX_TRANSLATION_M = 1e4
#: most beams and columns per sweep a lidar may have
MAX_LIDAR_BEAMS = 1024
MAX_LIDAR_COLUMNS = 65536
#: highest camera or lidar rate (Hz)
MAX_RATE_HZ = 10000.0


class RigError(UserError, ValueError):
    """A rig description is inconsistent or a file describing one is malformed (the message names where)."""


def _check_rate(where: str, rate_hz: float) -> None:
    if not (isinstance(rate_hz, int | float) and math.isfinite(rate_hz) and 0 < rate_hz <= MAX_RATE_HZ):
        raise RigError(f"{where}: rate_hz: expected a rate in (0, {MAX_RATE_HZ:g}] Hz, got {rate_hz!r}")


def check_pose(where: str, field_name: str, transform: np.ndarray) -> None:
    """A sensor's pose must be rigid (orthonormal rotation, det +1) and within MAX_TRANSLATION_M of the origin."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        raise RigError(f"{where}: {field_name}: expected a finite 4x4 transform")
    if not is_rigid(t):
        raise RigError(
            f"{where}: {field_name}: expected a rigid transform (orthonormal rotation with det +1, last row "
            "[0 0 0 1])"
        )
    dist = float(np.abs(t[:3, 3]).max())
    dist = float(np.linalg.norm(t[:3, 3])) if dist < MAX_TRANSLATION_M else dist
    if not dist < MAX_TRANSLATION_M:
        raise RigError(
            f"{where}: {field_name}.translation_m: expected within {MAX_TRANSLATION_M:g} m of the rig origin, "
            f"got {t[:3, 3].tolist()} ({dist:.4g} m)"
        )


def check_camera(model: CameraModel, where: str | None = None) -> None:
    """The numbers of a rig camera: size at most MAX_IMAGE_SIDE_PX, principal point inside the image (pixel
    centres run from 0 to width - 1, the image's edges are half a pixel beyond), pose rigid and bounded."""
    w = where or f"camera {model.name!r}"
    for field_name, v in (("width", model.width), ("height", model.height)):
        if not 0 < v <= MAX_IMAGE_SIDE_PX:
            raise RigError(f"{w}: {field_name}: expected 1 to {MAX_IMAGE_SIDE_PX} pixels, got {v}")
    for field_name, v, side in (("cx", model.cx, model.width), ("cy", model.cy, model.height)):
        if not -0.5 <= v <= side - 0.5:
            raise RigError(
                f"{w}: {field_name}: expected the principal point inside the image (-0.5 to {side - 0.5:g} px), "
                f"got {v:g}"
            )
    if not np.all(np.isfinite(model.K)):
        raise RigError(f"{w}: K: expected finite intrinsics")
    check_pose(w, "rig_from_camera", model.world_from_camera)


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """A camera of the rig: its calibrated model (pose = ``rig_from_camera``) and its timing."""

    model: CameraModel
    rate_hz: float = 25.0
    clock_offset_ns: int = 0
    #: rolling-shutter line time (ns per image row); 0 for a global shutter
    line_time_ns: float = 0.0

    def __post_init__(self) -> None:
        where = f"camera {self.model.name!r}"
        check_camera(self.model, where)
        _check_rate(where, self.rate_hz)
        if not (math.isfinite(self.line_time_ns) and 0 <= self.line_time_ns <= 1e9 / self.model.height):
            raise RigError(
                f"{where}: line_time_ns: expected 0 (global shutter) up to a readout of 1 s "
                f"({1e9 / self.model.height:g} ns per row), got {self.line_time_ns!r}"
            )

    @property
    def name(self) -> str:
        return self.model.name

    @property
    def rig_from_camera(self) -> np.ndarray:
        return self.model.world_from_camera


@dataclass(frozen=True, eq=False)
class LidarSpec:
    """A lidar of the rig: pose ``rig_from_lidar`` (lidar frame x forward, y left, z up) and its timing."""

    name: str
    rig_from_lidar: np.ndarray = field(default_factory=lambda: np.eye(4))
    rate_hz: float = 10.0
    clock_offset_ns: int = 0
    beams: int | None = None
    columns: int | None = None
    #: elevation of the lowest and highest beam, degrees (None when unknown)
    vertical_fov_deg: tuple[float, float] | None = None
    max_range_m: float | None = None

    def __post_init__(self) -> None:
        t = np.array(self.rig_from_lidar, dtype=np.float64)
        where = f"lidar {self.name!r}"
        if not is_rigid(t):
            raise RigError(f"{where}: rig_from_lidar must be a rigid 4x4 transform")
        check_pose(where, "rig_from_lidar", t)
        _check_rate(where, self.rate_hz)
        for field_name, v, most in (
            ("beams", self.beams, MAX_LIDAR_BEAMS),
            ("columns", self.columns, MAX_LIDAR_COLUMNS),
        ):
            if v is not None and not 0 < v <= most:
                raise RigError(f"{where}: {field_name}: expected 1 to {most}, got {v}")
        if self.max_range_m is not None and not (0 < self.max_range_m <= MAX_TRANSLATION_M):
            raise RigError(
                f"{where}: max_range_m: expected a range in (0, {MAX_TRANSLATION_M:g}] m, got {self.max_range_m!r}"
            )
        t.setflags(write=False)
        object.__setattr__(self, "rig_from_lidar", t)


@dataclass(frozen=True, eq=False)
class Box:
    """An oriented box in the rig frame (for example the machine's boom, an occluder). Extents in metres."""

    name: str
    rig_from_box: np.ndarray
    size_m: tuple[float, float, float]

    def __post_init__(self) -> None:
        t = np.array(self.rig_from_box, dtype=np.float64)
        if not is_rigid(t):
            raise RigError(f"box {self.name!r}: rig_from_box must be a rigid 4x4 transform")
        if len(self.size_m) != 3 or any(not (0 < s < MAX_TRANSLATION_M) for s in self.size_m):
            raise RigError(
                f"box {self.name!r}: size_m must be three positive lengths below {MAX_TRANSLATION_M:g} m, "
                f"got {self.size_m}"
            )
        check_pose(f"box {self.name!r}", "rig_from_box", t)
        t.setflags(write=False)
        object.__setattr__(self, "rig_from_box", t)
        object.__setattr__(self, "size_m", tuple(float(s) for s in self.size_m))

    def contains(self, points_in_rig: np.ndarray) -> np.ndarray:
        """Boolean mask of the (N, 3) rig-frame points inside the box."""
        p = np.asarray(points_in_rig, dtype=np.float64)
        box_from_rig = invert(self.rig_from_box)
        q = p @ box_from_rig[:3, :3].T + box_from_rig[:3, 3]
        half = np.asarray(self.size_m) / 2
        return np.all(np.abs(q) <= half, axis=-1)


@dataclass(frozen=True, eq=False)
class Rig:
    """Named cameras, lidars and occluder regions of one machine."""

    name: str = "rig"
    cameras: dict[str, CameraSpec] = field(default_factory=dict)
    lidars: dict[str, LidarSpec] = field(default_factory=dict)
    occluders: dict[str, Box] = field(default_factory=dict)

    def __post_init__(self) -> None:
        for kind, table in (("camera", self.cameras), ("lidar", self.lidars), ("occluder", self.occluders)):
            for key, item in table.items():
                if item.name != key:
                    raise RigError(f"{kind} stored under {key!r} is named {item.name!r}")
        clash = set(self.cameras) & set(self.lidars)
        if clash:
            raise RigError(f"sensor names must be unique across cameras and lidars: {sorted(clash)}")

    def camera(self, name: str) -> CameraModel:
        try:
            return self.cameras[name].model
        except KeyError:
            raise KeyError(
                f"rig {self.name!r} has no camera {name!r}; it has {sorted(self.cameras)}"
            ) from None

    def lidar(self, name: str) -> LidarSpec:
        try:
            return self.lidars[name]
        except KeyError:
            raise KeyError(f"rig {self.name!r} has no lidar {name!r}; it has {sorted(self.lidars)}") from None

    def camera_from_lidar(self, camera: str, lidar: str) -> np.ndarray:
        return invert(self.camera(camera).world_from_camera) @ self.lidar(lidar).rig_from_lidar

    @property
    def sensor_names(self) -> list[str]:
        return list(self.cameras) + list(self.lidars)
