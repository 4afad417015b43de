"""The rig: named cameras and lidars with calibration and timing, in the rig (machine base) frame, z up.

A camera's ``CameraModel.world_from_camera`` is its ``rig_from_camera``: the rig frame is the world of a rig.
Times are integer nanoseconds on the rig's capture clock; ``clock_offset_ns`` is what a sensor's own clock must
have added to read rig time (``rig_ns = sensor_ns + clock_offset_ns``).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teleview.geometry import CameraModel, invert, is_rigid

__all__ = ["CameraSpec", "LidarSpec", "Box", "Rig", "RigError"]


class RigError(ValueError):
    """A rig description is inconsistent or a file describing one is malformed (the message names where)."""


@dataclass(frozen=True, eq=False)
class CameraSpec:
    """A camera of the rig: its calibrated model (pose = ``rig_from_camera``) and its timing."""

    model: CameraModel
    rate_hz: float = 25.0
    clock_offset_ns: int = 0
    #: rolling-shutter line time (ns per image row); 0 for a global shutter
    line_time_ns: float = 0.0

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
        if not is_rigid(t):
            raise RigError(f"lidar {self.name!r}: rig_from_lidar must be a rigid 4x4 transform")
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
        if len(self.size_m) != 3 or any(not (s > 0) for s in self.size_m):
            raise RigError(f"box {self.name!r}: size_m must be three positive lengths, got {self.size_m}")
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
