"""Ego-motion: the rig's poses over time, per-point deskew of lidar scans, and points moved to a frame's time.

    from teleview.motion import EgoMotion, Trajectory, scan_at_time
    ego = EgoMotion(rig_from_lidar)                  # no pose stream: lidar odometry (kiss-icp)
    ego.add_scan(scan)                               # world_from_rig at the middle of the sweep
    moved = scan_at_time(scan, ego.trajectory, rig_from_lidar, frame.capture_ns)

See docs/motion.md.
"""

from .deskew import deskew_scan, points_at_time, scan_at_time
from .ego import EgoMotion, scan_poses
from .odometry import ODOMETRY_SOURCE, LidarOdometry, OdometryConfig, OdometryError
from .trajectory import Trajectory, TrajectoryError, se3_exp, se3_log

__all__ = [
    "Trajectory",
    "TrajectoryError",
    "se3_exp",
    "se3_log",
    "points_at_time",
    "scan_at_time",
    "deskew_scan",
    "LidarOdometry",
    "OdometryConfig",
    "OdometryError",
    "ODOMETRY_SOURCE",
    "EgoMotion",
    "scan_poses",
]
