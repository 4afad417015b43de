"""What every source delivers: camera ``Frame`` and lidar ``Scan``, immutable, times in integer nanoseconds."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teleview.errors import UserError
from teleview.rig import Rig

__all__ = ["Frame", "Scan", "StreamInfo", "SensorDataError"]


class SensorDataError(UserError, ValueError):
    """A frame or scan does not have the shape, dtype or values its type requires."""


def _freeze(a: np.ndarray) -> np.ndarray:
    if a.flags.writeable:
        a = a.view()
        a.setflags(write=False)
    return a


@dataclass(frozen=True, eq=False)
class Frame:
    """One camera image: (H, W, 3) uint8 RGB, the camera's name, capture time (ns, rig clock), sequence number.

    ``rig``: the rig this frame was captured with, where a source's calibration or image size changes from frame to
    frame (each KITTI object-benchmark frame has its own); it holds the cameras' models at this frame and the
    lidars' poses for the scan of the same instant. ``None`` (every other source): the source's ``rig``.
    """

    image: np.ndarray
    camera: str
    capture_ns: int
    seq: int
    rig: Rig | None = field(default=None, repr=False)

    def __post_init__(self) -> None:
        img = np.asarray(self.image)
        if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
            raise SensorDataError(
                f"frame {self.seq} of camera {self.camera!r}: image must be (H, W, 3) uint8 RGB, "
                f"got shape {img.shape} dtype {img.dtype}"
            )
        object.__setattr__(self, "image", _freeze(img))
        object.__setattr__(self, "capture_ns", int(self.capture_ns))
        object.__setattr__(self, "seq", int(self.seq))
        if self.rig is not None:
            if not isinstance(self.rig, Rig):
                raise SensorDataError(
                    f"frame {self.seq} of camera {self.camera!r}: rig must be a teleview.rig.Rig or None, "
                    f"got {type(self.rig).__name__}"
                )
            if self.camera not in self.rig.cameras:
                raise SensorDataError(
                    f"frame {self.seq} of camera {self.camera!r}: its rig {self.rig.name!r} has no camera "
                    f"{self.camera!r} (it has {sorted(self.rig.cameras)})"
                )
            size = self.rig.camera(self.camera).size
            if size != (img.shape[1], img.shape[0]):
                raise SensorDataError(
                    f"frame {self.seq} of camera {self.camera!r}: image is {img.shape[1]}x{img.shape[0]}, its "
                    f"rig {self.rig.name!r} says {size[0]}x{size[1]}"
                )

    @property
    def sensor(self) -> str:
        return self.camera

    @property
    def height(self) -> int:
        return int(self.image.shape[0])

    @property
    def width(self) -> int:
        return int(self.image.shape[1])


@dataclass(frozen=True, eq=False)
class Scan:
    """One lidar sweep in the lidar frame (x forward, y left, z up).

    ``points`` (N, 3) float32 metres; ``intensity`` (N,) float32; ``time_ns`` (N,) int64 per-point capture time on
    the rig clock; ``beam`` and ``column`` (N,) int16 ring and azimuth-column indices when the sensor has them;
    ``capture_ns`` the sweep's reference time (its start).
    """

    points: np.ndarray
    lidar: str
    capture_ns: int
    seq: int
    intensity: np.ndarray | None = None
    time_ns: np.ndarray | None = None
    beam: np.ndarray | None = None
    column: np.ndarray | None = None

    def __post_init__(self) -> None:
        pts = np.asarray(self.points)
        where = f"scan {self.seq} of lidar {self.lidar!r}"
        if pts.ndim != 2 or pts.shape[1] != 3:
            raise SensorDataError(f"{where}: points must be (N, 3), got shape {pts.shape}")
        pts = pts.astype(np.float32, copy=False)
        n = pts.shape[0]
        object.__setattr__(self, "points", _freeze(pts))
        specs = {"intensity": np.float32, "time_ns": np.int64, "beam": np.int16, "column": np.int16}
        for name, dtype in specs.items():
            val = getattr(self, name)
            if name == "intensity" and val is None:
                val = np.zeros(n, np.float32)
            if name == "time_ns" and val is None:
                val = np.full(n, int(self.capture_ns), np.int64)
            if val is None:
                continue
            arr = np.asarray(val)
            if arr.shape != (n,):
                raise SensorDataError(f"{where}: {name} must have shape ({n},), got {arr.shape}")
            object.__setattr__(self, name, _freeze(arr.astype(dtype, copy=False)))
        object.__setattr__(self, "capture_ns", int(self.capture_ns))
        object.__setattr__(self, "seq", int(self.seq))

    @property
    def sensor(self) -> str:
        return self.lidar

    def __len__(self) -> int:
        return int(self.points.shape[0])


@dataclass(frozen=True)
class StreamInfo:
    """One stream of a source: sensor name, kind ('camera' or 'lidar'), nominal rate in Hz."""

    name: str
    kind: str
    rate_hz: float
    extra: dict = field(default_factory=dict)
