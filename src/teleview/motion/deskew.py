"""Per-point motion compensation: every lidar point moved to one instant using the rig's trajectory.

A spinning lidar on a moving machine measures each point from a different pose: the sweep is skewed. Given the
rig's trajectory and each point's own capture time (``Scan.time_ns``), a point measured at ``t_i`` is moved into
the lidar frame at ``target_ns`` by ``lidar(target)_from_lidar(t_i) = lidar_from_rig @ rig(target)_from_rig(t_i)
@ rig_from_lidar``. Deskewing is moving to the sweep's reference time; drawing a scan into a camera frame is moving
to the frame's capture time.

Points on the machine itself (its boom, its bonnet) move with the lidar, not with the world: pass them as
``fixed`` and they stay where they were measured.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from teleview.geometry import invert
from teleview.sensors import Scan

from .trajectory import Trajectory

__all__ = ["points_at_time", "scan_at_time", "deskew_scan"]


@njit(cache=True, nogil=True)
def _move(pts, which, moves, out):  # pragma: no cover - compiled
    """out[i] = moves[which[i]] applied to pts[i] (rigid 4x4 transforms, float64)."""
    for i in range(pts.shape[0]):
        m = moves[which[i]]
        x, y, z = pts[i, 0], pts[i, 1], pts[i, 2]
        for k in range(3):
            out[i, k] = m[k, 0] * x + m[k, 1] * y + m[k, 2] * z + m[k, 3]


def points_at_time(
    points_in_lidar: np.ndarray,
    time_ns: np.ndarray,
    trajectory: Trajectory,
    rig_from_lidar: np.ndarray,
    target_ns: int,
    fixed: np.ndarray | None = None,
) -> np.ndarray:
    """(N, 3) float64 points in the lidar frame at ``target_ns``, from points measured at ``time_ns`` (N,)."""
    pts = np.asarray(points_in_lidar, dtype=np.float64)
    times = np.asarray(time_ns, dtype=np.int64).reshape(-1)
    if pts.ndim != 2 or pts.shape[1] != 3 or times.shape[0] != pts.shape[0]:
        raise ValueError(
            f"points_at_time: points must be (N, 3) with N times, got {pts.shape} and {times.shape}"
        )
    if pts.shape[0] == 0:
        return pts.copy()
    steps = np.diff(times)
    if np.all(steps >= 0):  # a sweep's points in time order (the usual case): runs of equal times, in one pass
        starts = np.concatenate(([0], np.flatnonzero(steps) + 1))
        uniq = times[starts]
        inv = np.repeat(np.arange(len(starts)), np.diff(np.append(starts, len(times))))
    else:
        uniq, inv = np.unique(times, return_inverse=True)
    rig_from_lidar = np.asarray(rig_from_lidar, dtype=np.float64)
    moves = np.einsum(
        "ij,njk,kl->nil", invert(rig_from_lidar), trajectory.relative(int(target_ns), uniq), rig_from_lidar
    )
    out = np.empty_like(pts)
    _move(np.ascontiguousarray(pts), np.asarray(inv, dtype=np.int64), np.ascontiguousarray(moves), out)
    if fixed is not None:
        f = np.asarray(fixed, dtype=bool).reshape(-1)
        out[f] = pts[f]
    return out


def scan_at_time(
    scan: Scan,
    trajectory: Trajectory,
    rig_from_lidar: np.ndarray,
    target_ns: int,
    fixed: np.ndarray | None = None,
) -> Scan:
    """The scan as if every point had been measured at ``target_ns`` (``time_ns`` and ``capture_ns`` set to it)."""
    pts = points_at_time(scan.points, scan.time_ns, trajectory, rig_from_lidar, target_ns, fixed)
    n = len(scan)
    return Scan(
        pts.astype(np.float32),
        scan.lidar,
        int(target_ns),
        scan.seq,
        intensity=scan.intensity,
        time_ns=np.full(n, int(target_ns), np.int64),
        beam=scan.beam,
        column=scan.column,
    )


def deskew_scan(
    scan: Scan,
    trajectory: Trajectory,
    rig_from_lidar: np.ndarray,
    reference_ns: int | None = None,
    fixed: np.ndarray | None = None,
) -> Scan:
    """The scan deskewed to ``reference_ns`` (default: its own ``capture_ns``, the sweep start)."""
    ref = scan.capture_ns if reference_ns is None else int(reference_ns)
    return scan_at_time(scan, trajectory, rig_from_lidar, ref, fixed)
