"""Configuration of the simulated mine drift: frozen dataclasses, with the defaults of the reference drift.

Frames and units: the rig frame is the sim's world (x along the drift, y left, z up, floor at z = 0); lengths in
metres, angles in degrees where the name says ``_deg``, times in integer nanoseconds (``_ns``) or seconds (``_s``).
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, replace

from teleview.errors import UserError
from teleview.rig.model import MAX_IMAGE_SIDE_PX, MAX_LIDAR_BEAMS, MAX_LIDAR_COLUMNS, MAX_RATE_HZ

__all__ = [
    "CameraConfig",
    "LidarConfig",
    "TunnelConfig",
    "BoomConfig",
    "MoverConfig",
    "LightConfig",
    "DriveConfig",
    "SimConfig",
    "SimConfigError",
]

#: walking speeds the issue asks for (a person walks at 0.7 to 2.8 m/s)
PERSON_SPEED_RANGE_M_S = (0.7, 2.8)
#: how fast the simulated machine may drive (m/s) and turn (deg/s)
MAX_DRIVE_SPEED_M_S = 5.0
MAX_YAW_RATE_DEG_S = 45.0


class SimConfigError(UserError, ValueError):
    """A sim configuration field has a value the simulator cannot use (the message names the field)."""


def _check(cond: bool, where: str, msg: str) -> None:
    if not cond:
        raise SimConfigError(f"{where}: {msg}")


@dataclass(frozen=True)
class CameraConfig:
    """One RGB camera on the machine, forward-looking along rig x by default.

    ``position_m`` is the optical centre in the rig frame; ``yaw_deg`` turns left about rig z, ``pitch_down_deg``
    tilts the optical axis down, ``roll_deg`` turns about the optical axis. ``dist`` are OpenCV distortion
    coefficients (k1, k2, p1, p2[, k3...]). ``sync_offset_ns`` delays every capture of this camera on the rig
    clock (frame ``seq`` is taken at ``seq / rate_hz + sync_offset_ns``). A frame's capture time is the middle
    of its exposure, and the image is the scene at that instant (global shutter, no motion blur).
    """

    name: str
    position_m: tuple[float, float, float] = (0.6, 0.35, 2.3)
    width: int = 1280
    height: int = 720
    fx_px: float = 700.0
    fy_px: float | None = None
    yaw_deg: float = 0.0
    pitch_down_deg: float = 6.0
    roll_deg: float = 0.0
    dist: tuple[float, ...] = ()
    rate_hz: float = 25.0
    sync_offset_ns: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        w = f"camera {self.name!r}"
        _check(bool(self.name), w, "name must be non-empty")
        _check(len(self.position_m) == 3, w, f"position_m must be (x, y, z) metres, got {self.position_m}")
        _check(
            0 < self.width <= MAX_IMAGE_SIDE_PX and 0 < self.height <= MAX_IMAGE_SIDE_PX,
            w,
            f"width/height must be 1 to {MAX_IMAGE_SIDE_PX} pixels, got {self.width}x{self.height}",
        )
        _check(
            all(math.isfinite(v) for v in self.position_m),
            w,
            f"position_m must be finite metres, got {self.position_m}",
        )
        _check(
            math.isfinite(self.fx_px) and self.fx_px > 0 and (self.fy_px is None or self.fy_px > 0),
            w,
            "fx_px/fy_px must be positive",
        )
        _check(
            math.isfinite(self.rate_hz) and 0 < self.rate_hz <= MAX_RATE_HZ,
            w,
            f"rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz, got {self.rate_hz}",
        )
        _check(
            len(self.dist) in (0, 4, 5, 8, 12),
            w,
            f"dist must have 0, 4, 5, 8 or 12 coefficients, got {len(self.dist)}",
        )


@dataclass(frozen=True)
class LidarConfig:
    """A spinning lidar modelled on the Ouster OS1-64 (64 beams, 1024 columns, 10 Hz, about +-16.6 deg).

    Beam 0 is the highest beam; column ``c`` points at azimuth ``pi - 2 pi c / columns`` in the lidar frame
    (x forward, y left, z up), so the scan starts facing backwards and sweeps clockwise seen from above, as an
    Ouster does; column ``c`` is measured at ``capture_ns + c * period / columns``.

    Range model per ray r and time tau: ``range = true + a_r sin(2 pi f_r tau + phi_r) + N(0, range_noise_sigma_m)``
    with ``2 a_r`` drawn uniform in ``[0.5, 1.5] * static_oscillation_p2p_m`` and ``f_r`` uniform in
    ``oscillation_freq_hz``: the per-ray static oscillation (zero-mean in time, so a temporal filter reduces it).
    Drop-outs: each ray's time is cut into blocks of ``dropout_mean_scans`` scans (a per-ray phase); a block is
    missing with probability ``dropout_rate``, so missing returns come and go per ray.
    """

    name: str = "lidar"
    position_m: tuple[float, float, float] = (0.4, 0.0, 2.75)
    yaw_deg: float = 0.0
    beams: int = 64
    columns: int = 1024
    rate_hz: float = 10.0
    vertical_fov_deg: tuple[float, float] = (-16.6, 16.6)
    max_range_m: float = 120.0
    range_noise_sigma_m: float = 0.002
    static_oscillation_p2p_m: float = 0.07
    oscillation_freq_hz: tuple[float, float] = (0.4, 1.6)
    dropout_rate: float = 0.02
    dropout_mean_scans: int = 3
    sync_offset_ns: int = 0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        w = f"lidar {self.name!r}"
        _check(
            1 <= self.beams <= MAX_LIDAR_BEAMS and 1 <= self.columns <= MAX_LIDAR_COLUMNS,
            w,
            f"beams must be 1 to {MAX_LIDAR_BEAMS} and columns 1 to {MAX_LIDAR_COLUMNS}, "
            f"got {self.beams}/{self.columns}",
        )
        _check(
            math.isfinite(self.rate_hz) and 0 < self.rate_hz <= MAX_RATE_HZ,
            w,
            f"rate_hz must be in (0, {MAX_RATE_HZ:g}] Hz, got {self.rate_hz}",
        )
        lo, hi = self.vertical_fov_deg
        _check(
            -90 < lo <= hi < 90,
            w,
            f"vertical_fov_deg must be (low, high) within (-90, 90), got {self.vertical_fov_deg}",
        )
        _check(self.max_range_m > 0, w, "max_range_m must be positive")
        _check(self.range_noise_sigma_m >= 0, w, "range_noise_sigma_m must be >= 0")
        _check(self.static_oscillation_p2p_m >= 0, w, "static_oscillation_p2p_m must be >= 0")
        flo, fhi = self.oscillation_freq_hz
        _check(
            0 <= flo <= fhi,
            w,
            f"oscillation_freq_hz must be (low, high) with 0 <= low <= high, got {self.oscillation_freq_hz}",
        )
        _check(0 <= self.dropout_rate < 1, w, f"dropout_rate must be in [0, 1), got {self.dropout_rate}")
        _check(self.dropout_mean_scans >= 1, w, "dropout_mean_scans must be >= 1")

    @property
    def period_ns(self) -> int:
        return round(1e9 / self.rate_hz)


@dataclass(frozen=True)
class TunnelConfig:
    """The drift: flat floor at z = 0, elliptic arch walls and roof with a smooth radial roughness.

    The cross-section is the ellipse ``(y / a)^2 + ((z - zc) / b)^2 = 1`` cut by the floor, with ``a =
    wall_bulge * width_m / 2`` and ``zc, b`` chosen so the floor is ``width_m`` wide and the crown ``height_m``
    high. The wall is displaced by a sum of ``roughness_waves`` 3D sine waves (wavelengths in
    ``roughness_wavelength_m``) whose amplitudes add up to ``roughness_m``. End faces at ``x_start_m`` and
    ``x_end_m`` close the drift.
    """

    x_start_m: float = -10.0
    x_end_m: float = 60.0
    width_m: float = 5.0
    height_m: float = 4.5
    wall_bulge: float = 1.08
    roughness_m: float = 0.25
    roughness_waves: int = 8
    roughness_wavelength_m: tuple[float, float] = (0.6, 5.0)

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        w = "tunnel"
        _check(self.x_end_m > self.x_start_m, w, "x_end_m must exceed x_start_m")
        _check(self.width_m > 0 and self.height_m > 0, w, "width_m and height_m must be positive")
        _check(self.wall_bulge >= 1.0, w, f"wall_bulge must be >= 1, got {self.wall_bulge}")
        _check(
            0 <= self.roughness_m < 0.25 * min(self.width_m, self.height_m),
            w,
            "roughness_m must be >= 0 and small against the section",
        )
        _check(self.roughness_waves >= 0, w, "roughness_waves must be >= 0")
        lo, hi = self.roughness_wavelength_m
        _check(0 < lo <= hi, w, "roughness_wavelength_m must be (low, high) with 0 < low <= high")

    def ellipse(self) -> tuple[float, float, float]:
        """(a, b, zc) of the section ellipse, metres."""
        a = self.wall_bulge * self.width_m / 2
        s = math.sqrt(max(0.0, 1.0 - (self.width_m / (2 * a)) ** 2))
        b = self.height_m / (1 + s)
        return a, b, self.height_m - b


@dataclass(frozen=True)
class BoomConfig:
    """The machine's boom: an oriented box from ``start_m`` to ``end_m`` (rig frame), ``width_m`` x ``height_m``.

    It becomes the rig's occluder ``Box`` (named ``name``); its x axis runs along the boom, its y axis is
    horizontal.
    """

    name: str = "boom"
    start_m: tuple[float, float, float] = (1.0, 0.8, 1.5)
    end_m: tuple[float, float, float] = (6.0, 0.15, 2.05)
    width_m: float = 0.45
    height_m: float = 0.55

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        w = f"boom {self.name!r}"
        d = [e - s for s, e in zip(self.start_m, self.end_m, strict=True)]
        _check(math.hypot(*d) > 0, w, "start_m and end_m must differ")
        _check(math.hypot(d[0], d[1]) > 1e-6, w, "the boom must not be vertical (its y axis is horizontal)")
        _check(self.width_m > 0 and self.height_m > 0, w, "width_m and height_m must be positive")


@dataclass(frozen=True)
class MoverConfig:
    """A moving object on the floor: 'person' (a vertical capsule) or 'vehicle' (a box heading along its path).

    It moves at ``speed_m_s`` along the polyline ``waypoints_m`` ((x, y) on the floor, rig frame), starting at
    ``start_s`` from the first waypoint; ``mode`` is 'pingpong' (back and forth), 'loop' (back to the first
    waypoint) or 'once' (stops at the last). ``size_m`` is (length, width, height): a person uses width/2 as its
    radius and height as its height.
    """

    name: str
    kind: str = "person"
    waypoints_m: tuple[tuple[float, float], ...] = ((25.0, 1.2), (6.0, 0.8))
    speed_m_s: float = 1.4
    size_m: tuple[float, float, float] = (0.5, 0.5, 1.8)
    start_s: float = 0.0
    mode: str = "pingpong"

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        w = f"mover {self.name!r}"
        _check(
            self.kind in ("person", "vehicle"), w, f"kind must be 'person' or 'vehicle', got {self.kind!r}"
        )
        _check(len(self.waypoints_m) >= 1, w, "waypoints_m needs at least one (x, y) point")
        _check(all(len(p) == 2 for p in self.waypoints_m), w, "waypoints_m must be (x, y) pairs in metres")
        _check(
            self.mode in ("pingpong", "loop", "once"),
            w,
            f"mode must be 'pingpong', 'loop' or 'once', got {self.mode!r}",
        )
        _check(
            len(self.size_m) == 3 and all(s > 0 for s in self.size_m),
            w,
            "size_m must be three positive lengths",
        )
        _check(self.speed_m_s >= 0, w, f"speed_m_s must be >= 0, got {self.speed_m_s}")
        if self.kind == "person" and len(self.waypoints_m) > 1:
            lo, hi = PERSON_SPEED_RANGE_M_S
            _check(
                lo <= self.speed_m_s <= hi,
                w,
                f"a person walks at {lo} to {hi} m/s, got speed_m_s={self.speed_m_s}",
            )


@dataclass(frozen=True)
class LightConfig:
    """Headlights: point lights on the machine (rig frame, metres) with falloff ``1 / (1 + (d / falloff_m)^2)``."""

    positions_m: tuple[tuple[float, float, float], ...] = ((0.9, 0.9, 2.0), (0.9, -0.9, 2.0), (0.5, 0.0, 3.0))
    intensity: tuple[float, ...] = (0.9, 0.9, 0.6)
    falloff_m: float = 9.0
    ambient: float = 0.18
    exposure: float = 1.8

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check(
            len(self.positions_m) == len(self.intensity),
            "lights",
            "positions_m and intensity must have the same length",
        )
        _check(self.falloff_m > 0, "lights", "falloff_m must be positive")


@dataclass(frozen=True)
class DriveConfig:
    """The machine drives on the floor: ``segments`` of (start_s, speed_m_s, yaw_rate_deg_s), each held until the
    next one starts (the first starts at 0 s and also covers negative times), from ``start_m`` (x, y on the
    floor, drift frame) heading ``heading_deg`` (about z, 0 = along the drift).

    Within a segment the machine moves along its own x axis at constant speed and turns at a constant rate, so
    its pose is exact in closed form (an arc). The drift frame is the world; the rig (cameras, lidar, boom,
    lights) moves with the machine.
    """

    segments: tuple[tuple[float, float, float], ...] = ((0.0, 3.0, 0.0),)
    start_m: tuple[float, float] = (0.0, 0.0)
    heading_deg: float = 0.0

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        w = "drive"
        _check(len(self.segments) >= 1, w, "segments needs at least one (start_s, speed_m_s, yaw_rate_deg_s)")
        _check(
            all(len(g) == 3 and all(math.isfinite(v) for v in g) for g in self.segments),
            w,
            f"segments must be (start_s, speed_m_s, yaw_rate_deg_s) finite numbers, got {self.segments}",
        )
        starts = [g[0] for g in self.segments]
        _check(starts[0] == 0, w, f"the first segment must start at 0 s, got {starts[0]}")
        _check(
            all(b > a for a, b in zip(starts, starts[1:], strict=False)),
            w,
            f"segment start_s must increase, got {starts}",
        )
        _check(
            all(0 <= g[1] <= MAX_DRIVE_SPEED_M_S for g in self.segments),
            w,
            f"speed_m_s must be in [0, {MAX_DRIVE_SPEED_M_S:g}], got {[g[1] for g in self.segments]}",
        )
        _check(
            all(abs(g[2]) <= MAX_YAW_RATE_DEG_S for g in self.segments),
            w,
            f"yaw_rate_deg_s must be within +-{MAX_YAW_RATE_DEG_S:g}, got {[g[2] for g in self.segments]}",
        )
        _check(
            len(self.start_m) == 2 and all(math.isfinite(v) for v in self.start_m),
            w,
            f"start_m must be (x, y) finite metres, got {self.start_m}",
        )
        _check(math.isfinite(self.heading_deg), w, f"heading_deg must be finite, got {self.heading_deg}")


def _default_cameras() -> tuple[CameraConfig, ...]:
    return (
        CameraConfig("cam_a", position_m=(0.6, 0.35, 2.3)),
        CameraConfig("cam_b", position_m=(0.6, -0.35, 2.3)),
    )


def _default_movers() -> tuple[MoverConfig, ...]:
    return (
        MoverConfig("person", "person", ((25.0, 1.2), (6.0, 0.6)), 1.4, (0.5, 0.5, 1.8)),
        MoverConfig("vehicle", "vehicle", ((48.0, -1.1), (14.0, -1.1)), 3.0, (4.5, 2.0, 2.2)),
    )


@dataclass(frozen=True)
class SimConfig:
    """Everything the simulated rig needs; the same config and seed give the same frames and scans, bit for bit."""

    seed: int = 0
    cameras: tuple[CameraConfig, ...] = field(default_factory=_default_cameras)
    lidar: LidarConfig | None = field(default_factory=LidarConfig)
    tunnel: TunnelConfig = field(default_factory=TunnelConfig)
    boom: BoomConfig | None = field(default_factory=BoomConfig)
    movers: tuple[MoverConfig, ...] = field(default_factory=_default_movers)
    lights: LightConfig = field(default_factory=LightConfig)
    rig_name: str = "sim_mine_drift"
    #: the machine drives (``None``: it stands at the drift frame's origin)
    drive: DriveConfig | None = None

    def __post_init__(self) -> None:
        self.validate()

    def validate(self) -> None:
        _check(
            isinstance(self.seed, int) and self.seed >= 0,
            "seed",
            f"must be a non-negative int, got {self.seed!r}",
        )
        names = [c.name for c in self.cameras] + ([self.lidar.name] if self.lidar else [])
        _check(len(set(names)) == len(names), "cameras/lidar", f"sensor names must be unique, got {names}")
        mnames = [m.name for m in self.movers]
        _check(len(set(mnames)) == len(mnames), "movers", f"mover names must be unique, got {mnames}")
        for part in (*self.cameras, *self.movers, self.tunnel, self.lights):
            part.validate()
        if self.lidar is not None:
            self.lidar.validate()
        if self.boom is not None:
            self.boom.validate()
        if self.drive is not None:
            self.drive.validate()

    # -- presets for tests and previews -----------------------------------------------------------------------
    def with_camera_size(self, width: int, height: int) -> SimConfig:
        """The same rig with every camera at ``width`` x ``height`` (focal length scaled with the width)."""
        cams = []
        for c in self.cameras:
            f = width / c.width
            fy = None if c.fy_px is None else c.fy_px * height / c.height
            cams.append(replace(c, width=width, height=height, fx_px=c.fx_px * f, fy_px=fy))
        return replace(self, cameras=tuple(cams))

    def with_lidar(self, **changes) -> SimConfig:
        """The same rig with lidar fields changed (for example ``columns=256`` for fast tests)."""
        if self.lidar is None:
            raise SimConfigError("lidar: this config has no lidar to change")
        return replace(self, lidar=replace(self.lidar, **changes))

    def camera(self, name: str) -> CameraConfig:
        for c in self.cameras:
            if c.name == name:
                return c
        raise KeyError(f"sim config has no camera {name!r}; it has {[c.name for c in self.cameras]}")
