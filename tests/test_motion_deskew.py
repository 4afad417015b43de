"""Trajectories and per-point deskew against an analytic drive: constant speed and yaw rate, poses in closed form."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from teleview.geometry import as_transform, invert, rotation_z
from teleview.motion import (
    Trajectory,
    TrajectoryError,
    deskew_scan,
    points_at_time,
    scan_at_time,
    se3_exp,
    se3_log,
)
from teleview.sensors import Scan

SPEED_M_S = 3.0
YAW_RATE_RAD_S = 0.35
START = as_transform(rotation_z(0.2), [2.0, -1.0, 0.0])
RIG_FROM_LIDAR = as_transform(rotation_z(0.1), [0.4, 0.05, 2.75])


def analytic_pose(t_s):
    """world_from_rig of a machine driving at SPEED_M_S along its x axis and turning at YAW_RATE_RAD_S: a circle
    of radius v / w, x = R sin(w t), y = R (1 - cos(w t)) in the start frame."""
    t = np.atleast_1d(np.asarray(t_s, dtype=np.float64))
    r = SPEED_M_S / YAW_RATE_RAD_S
    out = []
    for ti in t:
        th = YAW_RATE_RAD_S * ti
        out.append(START @ as_transform(rotation_z(th), [r * np.sin(th), r * (1 - np.cos(th)), 0.0]))
    return np.stack(out)


def sampled(period_s=0.1, n=8, t0_s=0.0) -> Trajectory:
    times = t0_s + period_s * np.arange(n)
    return Trajectory(np.round(times * 1e9).astype(np.int64), analytic_pose(times), "analytic")


def test_se3_exp_and_log_invert_each_other_and_match_rodrigues(rng):
    for _ in range(20):
        xi = np.concatenate([rng.normal(0, 2, 3), rng.normal(0, 1, 3)])
        t = se3_exp(xi)
        r_cv, _ = cv2.Rodrigues(xi[3:])
        np.testing.assert_allclose(t[:3, :3], r_cv, atol=1e-12)
        np.testing.assert_allclose(se3_log(t), xi, atol=1e-9)
    tiny = np.array([0.1, 0, 0, 0, 0, 1e-9])
    np.testing.assert_allclose(se3_log(se3_exp(tiny)), tiny, atol=1e-15)


def test_trajectory_reproduces_a_constant_speed_and_turn_rate_drive_between_and_past_samples():
    """Oracle: the analytic circle. A constant twist is exact however far apart the samples are (10 Hz here),
    and continues past the last sample; linear interpolation of positions would be off by millimetres."""
    traj = sampled()
    q = np.linspace(-0.05, 0.95, 57)  # before the first, between, and 0.25 s past the last sample
    got = traj.pose_at(np.round(q * 1e9).astype(np.int64))
    want = analytic_pose(np.round(q * 1e9) * 1e-9)
    np.testing.assert_allclose(got, want, atol=1e-9)
    # the naive alternative the oracle must rule out: positions linearly between samples
    lin = 0.5 * (traj.world_from_rig[0, :3, 3] + traj.world_from_rig[1, :3, 3])
    assert np.linalg.norm(lin - analytic_pose(0.05)[0, :3, 3]) > 1e-3
    v, w = traj.velocity_at(300_000_000)
    np.testing.assert_allclose(v, [SPEED_M_S, 0, 0], atol=1e-9)
    np.testing.assert_allclose(w, [0, 0, YAW_RATE_RAD_S], atol=1e-9)
    rel = traj.relative(400_000_000, 100_000_000)
    np.testing.assert_allclose(rel, invert(analytic_pose(0.4)[0]) @ analytic_pose(0.1)[0], atol=1e-9)


def _world_points(rng, n=3000):
    """Points on walls 3 to 40 m from the start, all around."""
    az = rng.uniform(-np.pi, np.pi, n)
    rr = rng.uniform(3, 40, n)
    return np.column_stack([2 + rr * np.cos(az), -1 + rr * np.sin(az), rng.uniform(-1, 4, n)])


def _measured_scan(rng, t0_s=0.2, sweep_s=0.1):
    """A rolling sweep: point i measured at its own time from the analytic pose at that time."""
    world = _world_points(rng)
    n = len(world)
    t_ns = np.round((t0_s + np.sort(rng.uniform(0, sweep_s, n))) * 1e9).astype(np.int64)
    lidar_from_world = np.array([invert(p @ RIG_FROM_LIDAR) for p in analytic_pose(t_ns * 1e-9)])
    pts = np.einsum("nij,nj->ni", lidar_from_world[:, :3, :3], world) + lidar_from_world[:, :3, 3]
    return world, Scan(pts.astype(np.float32), "lidar", round(t0_s * 1e9), 2, time_ns=t_ns)


def test_deskew_moves_every_point_to_where_the_lidar_sees_it_at_the_target_time(rng):
    """Oracle: each world point seen from the analytic lidar pose at the target time. Points measured over a
    100 ms sweep at 3 m/s and 20 deg/s are off by up to 0.3 m before; after, by float32 rounding only."""
    world, scan = _measured_scan(rng)
    traj = sampled()
    for target_s in (0.2, 0.25, 0.325):  # sweep start, mid-sweep, a camera 25 ms after the sweep ended
        target_ns = round(target_s * 1e9)
        want = (world @ invert(analytic_pose(target_s)[0] @ RIG_FROM_LIDAR)[:3, :3].T) + invert(
            analytic_pose(target_s)[0] @ RIG_FROM_LIDAR
        )[:3, 3]
        before = np.linalg.norm(scan.points - want, axis=1)
        got = points_at_time(scan.points, scan.time_ns, traj, RIG_FROM_LIDAR, target_ns)
        after = np.linalg.norm(got - want, axis=1)
        assert np.median(before) > 0.05, target_s
        assert after.max() < 2e-5, (target_s, after.max())
    moved = scan_at_time(scan, traj, RIG_FROM_LIDAR, 325_000_000)
    assert moved.capture_ns == 325_000_000 and np.all(moved.time_ns == 325_000_000)
    assert moved.seq == scan.seq and len(moved) == len(scan)
    desk = deskew_scan(scan, traj, RIG_FROM_LIDAR)
    assert desk.capture_ns == scan.capture_ns


def test_points_on_the_machine_stay_where_they_were_measured(rng):
    _, scan = _measured_scan(rng)
    fixed = np.zeros(len(scan), bool)
    fixed[::7] = True
    got = points_at_time(scan.points, scan.time_ns, sampled(), RIG_FROM_LIDAR, 600_000_000, fixed)
    np.testing.assert_array_equal(got[fixed], scan.points[fixed].astype(np.float64))
    moved = np.linalg.norm(got[~fixed] - scan.points[~fixed], axis=1)
    assert np.median(moved) > 0.5 and moved.min() > 0.01


def test_a_standing_rig_leaves_every_point_exactly_where_it_was(rng):
    _, scan = _measured_scan(rng)
    still = Trajectory(np.array([0, 10**9]), np.stack([START, START]), "standing")
    got = points_at_time(scan.points, scan.time_ns, still, RIG_FROM_LIDAR, 450_000_000)
    np.testing.assert_allclose(got, scan.points, atol=1e-6)


def test_trajectory_refuses_unordered_times_and_non_rigid_poses():
    with pytest.raises(TrajectoryError, match="increase strictly; sample 2"):
        Trajectory(np.array([0, 5, 5]), np.stack([np.eye(4)] * 3))
    bad = np.stack([np.eye(4), np.eye(4)])
    bad[1, 0, 0] = 2.0
    with pytest.raises(TrajectoryError, match="pose 1 is not a rigid"):
        Trajectory(np.array([0, 1]), bad)
    with pytest.raises(TrajectoryError, match="one pose per time"):
        Trajectory(np.array([0, 1]), np.stack([np.eye(4)] * 3))
