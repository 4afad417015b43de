"""Ego-motion for a pipeline: the rig's poses from the source's pose stream when it has one, otherwise from
lidar odometry, with a bounded history."""

from __future__ import annotations

from collections import deque
from collections.abc import Iterable

import numpy as np

from teleview.sensors import Scan

from .odometry import LidarOdometry, OdometryConfig
from .trajectory import Trajectory

__all__ = ["EgoMotion", "scan_poses"]


class EgoMotion:
    """The rig's trajectory over the last ``history_s`` seconds.

    ``poses``: a trajectory the source delivers (sim truth, KITTI poses, a recorded pose stream); live poses can
    be added with :meth:`add_pose`. Without poses, :meth:`add_scan` estimates them with :class:`LidarOdometry`.
    :attr:`source` says which ('poses', ``name`` when given, or the odometry's name).
    """

    def __init__(
        self,
        rig_from_lidar: np.ndarray | None = None,
        poses: Trajectory | None = None,
        odometry: OdometryConfig | None = None,
        history_s: float = 10.0,
        use_odometry: bool | None = None,
        name: str | None = None,
    ):
        if not (np.isfinite(history_s) and history_s > 0):
            raise ValueError(f"ego-motion: history_s must be positive seconds, got {history_s}")
        self.history_ns = round(history_s * 1e9)
        self._times: deque[int] = deque()
        self._poses: deque[np.ndarray] = deque()
        self._traj: Trajectory | None = None
        self._source = poses.source if poses is not None else "poses"
        if poses is not None:
            for t, p in zip(poses.times_ns, poses.world_from_rig, strict=True):
                self._times.append(int(t))
                self._poses.append(np.array(p))
        odo = poses is None if use_odometry is None else use_odometry
        self.odometry = LidarOdometry(rig_from_lidar, odometry) if odo else None
        if self.odometry is not None:
            self._source = "lidar odometry (kiss-icp)"
        if name is not None:  # the pose stream's own name (e.g. 'sim truth'), for poses added live
            self._source = name
        #: scans the odometry could not register (dropped, counted)
        self.failed_scans = 0

    @property
    def source(self) -> str:
        return self._source

    def add_pose(self, t_ns: int, world_from_rig: np.ndarray) -> None:
        """One sample of the source's pose stream (times increasing; an older or repeated time is ignored)."""
        t = int(t_ns)
        if self._times and t <= self._times[-1]:
            return
        self._times.append(t)
        self._poses.append(np.asarray(world_from_rig, dtype=np.float64).copy())
        self._trim()

    def add_scan(self, scan: Scan) -> np.ndarray | None:
        """With odometry: register the scan and return ``world_from_rig`` at its reference time (``None`` when it
        could not be registered). With a pose stream: the pose at the scan's start, when known."""
        if self.odometry is None:
            traj = self.trajectory
            return None if traj is None else traj.pose_at(scan.capture_ns)
        try:
            pose = self.odometry.register(scan)
        except Exception:  # a live pipeline never dies of one scan: drop it, count it
            self.failed_scans += 1
            return None
        self.add_pose(LidarOdometry.reference_ns(scan), pose)
        return pose

    def _trim(self) -> None:
        self._traj = None
        while len(self._times) > 2 and self._times[-1] - self._times[0] > self.history_ns:
            self._times.popleft()
            self._poses.popleft()

    @property
    def trajectory(self) -> Trajectory | None:
        """The poses held, as a Trajectory (``None`` before the first pose)."""
        if not self._times:
            return None
        if self._traj is None:
            self._traj = Trajectory(np.array(self._times), np.stack(self._poses), self._source)
        return self._traj


def scan_poses(
    scans: Iterable[Scan],
    rig_from_lidar: np.ndarray | None = None,
    poses: Trajectory | None = None,
    odometry: OdometryConfig | None = None,
) -> Trajectory:
    """``world_from_rig`` at each scan's reference time: looked up in ``poses`` when given, else estimated with
    lidar odometry (then the times are the middle of each sweep, see :meth:`LidarOdometry.reference_ns`)."""
    if poses is not None:
        scans = list(scans)
        times = np.array([s.capture_ns for s in scans], dtype=np.int64)
        return Trajectory(times, poses.pose_at(times), poses.source)
    odo = LidarOdometry(rig_from_lidar, odometry)
    for s in scans:
        odo.register(s)
    traj = odo.trajectory
    if traj is None:
        raise ValueError("scan_poses: no scans")
    return traj
