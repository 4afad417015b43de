"""Lidar odometry: the rig's poses estimated from its lidar scans with KISS-ICP (point-to-point ICP against a
voxel map of the recent scans, with an adaptive correspondence threshold; Vizzo et al., RA-L 2023).

teleview deskews each scan itself (:mod:`teleview.motion.deskew`, the constant-velocity prediction from the last
two poses) when its points carry different times, and hands KISS-ICP the deskewed points; scans whose points all
share one time (KITTI's odometry scans are already motion-compensated) go in as they are. The world frame is the
rig frame at the first scan.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleview.errors import UserError
from teleview.geometry import invert
from teleview.sensors import Scan

from .deskew import points_at_time
from .trajectory import Trajectory

__all__ = ["OdometryConfig", "LidarOdometry", "OdometryError", "ODOMETRY_SOURCE"]

ODOMETRY_SOURCE = "lidar odometry (kiss-icp)"
#: the share of the distance travelled that the odometry's position drifts by (kiss-icp on KITTI's odometry
#: sequences: about 1.2 %, benchmarks/bench_motion.py), so the share of the machine's velocity it misses
ODOMETRY_DRIFT = 0.012


class OdometryError(UserError, RuntimeError):
    """Lidar odometry cannot run (the library is missing) or was given a scan it cannot use."""


@dataclass(frozen=True)
class OdometryConfig:
    """KISS-ICP settings. ``voxel_size_m`` ``None``: ``max_range_m / 100`` (KISS-ICP's rule). ``deskew``:
    compensate each sweep's own motion when its points carry their times. ``threads`` 0: all cores."""

    max_range_m: float = 100.0
    min_range_m: float = 0.0
    voxel_size_m: float | None = None
    max_points_per_voxel: int = 20
    initial_threshold_m: float = 2.0
    min_motion_m: float = 0.1
    deskew: bool = True
    threads: int = 0

    def __post_init__(self) -> None:
        if not (np.isfinite(self.max_range_m) and self.max_range_m > 0):
            raise ValueError(
                f"odometry: max_range_m must be a positive number of metres, got {self.max_range_m}"
            )
        if not (0 <= self.min_range_m < self.max_range_m):
            raise ValueError(
                f"odometry: min_range_m must be in [0, max_range_m), got {self.min_range_m} (max "
                f"{self.max_range_m})"
            )
        if self.voxel_size_m is not None and not (np.isfinite(self.voxel_size_m) and self.voxel_size_m > 0):
            raise ValueError(
                f"odometry: voxel_size_m must be positive metres or None, got {self.voxel_size_m}"
            )
        if self.max_points_per_voxel < 1 or self.threads < 0:
            raise ValueError("odometry: max_points_per_voxel must be >= 1 and threads >= 0")
        if not (self.initial_threshold_m > 0 and self.min_motion_m >= 0):
            raise ValueError("odometry: initial_threshold_m must be > 0 and min_motion_m >= 0")


def _kiss(config: OdometryConfig):
    try:
        from kiss_icp.config.parser import load_config
        from kiss_icp.kiss_icp import KissICP
    except ImportError as exc:  # pragma: no cover - kiss-icp is a dependency
        raise OdometryError(
            f"lidar odometry needs the kiss-icp package (pip install kiss-icp): {exc}"
        ) from None
    cfg = load_config(None)
    cfg.data.max_range = float(config.max_range_m)
    cfg.data.min_range = float(config.min_range_m)
    cfg.data.deskew = False  # teleview deskews with the scan's own point times
    cfg.mapping.voxel_size = float(config.voxel_size_m or config.max_range_m / 100.0)
    cfg.mapping.max_points_per_voxel = int(config.max_points_per_voxel)
    cfg.adaptive_threshold.initial_threshold = float(config.initial_threshold_m)
    cfg.adaptive_threshold.min_motion_th = float(config.min_motion_m)
    cfg.registration.max_num_threads = int(config.threads)
    return KissICP(cfg)


class LidarOdometry:
    """Register scans one after the other; :meth:`register` returns ``world_from_rig`` at the scan's reference
    time (the middle of its sweep), :attr:`trajectory` holds every pose so far."""

    def __init__(self, rig_from_lidar: np.ndarray | None = None, config: OdometryConfig | None = None):
        self.config = config or OdometryConfig()
        self.rig_from_lidar = np.eye(4) if rig_from_lidar is None else np.asarray(rig_from_lidar, np.float64)
        self._lidar_from_rig = invert(self.rig_from_lidar)
        self._kiss = _kiss(self.config)
        self._times: list[int] = []
        self._poses: list[np.ndarray] = []

    @staticmethod
    def reference_ns(scan: Scan) -> int:
        """The instant a scan's pose refers to: the middle of its points' times."""
        t = scan.time_ns
        if len(t) == 0:
            return int(scan.capture_ns)
        return int(t.min()) + (int(t.max()) - int(t.min())) // 2

    def register(self, scan: Scan) -> np.ndarray:
        """Add one scan; ``world_from_rig`` (4, 4) at :meth:`reference_ns` of the scan."""
        ref = self.reference_ns(scan)
        if self._times and ref <= self._times[-1]:
            raise OdometryError(
                f"scan {scan.seq} of lidar {scan.lidar!r}: its time {ref} ns is not after the previous scan's "
                f"({self._times[-1]} ns)"
            )
        pts = np.asarray(scan.points, dtype=np.float64)
        pts = pts[np.all(np.isfinite(pts), axis=1)] if not np.all(np.isfinite(pts)) else pts
        times = scan.time_ns
        if self.config.deskew and len(times) and times.max() != times.min() and len(self._times) >= 2:
            # predict this sweep's motion from the last interval (constant velocity), as KISS-ICP does
            last = self.trajectory.window(self._times[-2], self._times[-1])
            ok = np.all(np.isfinite(np.asarray(scan.points)), axis=1)
            pts = points_at_time(pts, times[ok], last, self.rig_from_lidar, ref)
        if len(pts) < 10:
            raise OdometryError(
                f"scan {scan.seq} of lidar {scan.lidar!r}: {len(pts)} points, too few to register"
            )
        self._kiss.register_frame(np.ascontiguousarray(pts), np.array([]))
        world_from_lidar = np.asarray(self._kiss.last_pose, dtype=np.float64)
        pose = self.rig_from_lidar @ world_from_lidar @ self._lidar_from_rig
        self._times.append(ref)
        self._poses.append(pose)
        return pose.copy()

    @property
    def trajectory(self) -> Trajectory | None:
        if not self._times:
            return None
        return Trajectory(np.array(self._times), np.stack(self._poses), ODOMETRY_SOURCE)
