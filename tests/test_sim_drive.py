"""The driving sim: exact poses, rolling lidar columns cast from their own poses, cameras at their capture time."""

from __future__ import annotations

import math

import numpy as np
import pytest

from teleview.evaluation.motion import edge_points, sim_reprojection
from teleview.geometry import as_transform, rotation_z, transform_points
from teleview.sim import DriveConfig, MineDrift, MoverConfig, SimConfig, SimConfigError

X_END_M = 60.0  # the drift's far end face (TunnelConfig.x_end_m), a plane


def _cfg(drive, **kw):
    return SimConfig(seed=0, boom=None, movers=(), drive=drive, **kw).with_camera_size(160, 90)


@pytest.fixture(scope="module")
def turning():
    return MineDrift(_cfg(DriveConfig(segments=((0.0, 3.0, 4.0), (0.25, 2.0, -6.0)), start_m=(1.0, 0.2))))


def test_poses_follow_the_profile_in_closed_form(turning):
    """Oracle: arcs by hand. Segment 1 (3 m/s, 4 deg/s) for 0.25 s from (1, 0.2), then 2 m/s at -6 deg/s."""

    def arc(v, w_deg, t):
        w = math.radians(w_deg)
        r = v / w
        return as_transform(rotation_z(w * t), [r * math.sin(w * t), r * (1 - math.cos(w * t)), 0])

    p1 = as_transform(None, [1.0, 0.2, 0]) @ arc(3.0, 4.0, 0.25)
    np.testing.assert_allclose(turning.world_from_rig(250_000_000), p1, atol=1e-12)
    np.testing.assert_allclose(turning.world_from_rig(600_000_000), p1 @ arc(2.0, -6.0, 0.35), atol=1e-12)
    traj = turning.pose_trajectory(np.arange(0, 8) * 100_000_000)
    assert traj.source == "sim truth"
    np.testing.assert_allclose(traj.pose_at(170_000_000), turning.world_from_rig(170_000_000), atol=1e-9)


def test_each_lidar_column_is_cast_from_the_pose_at_its_own_time(turning):
    """Oracle: the drift's end face is the plane x = 60 m. Points on it, placed in the drift frame with the pose
    at each point's own time, lie on it to float32 precision; placed with the sweep-start pose they do not."""
    scan = turning.lidar_truth(3)
    rig_from_lidar = turning.rig.lidar("lidar").rig_from_lidar
    w = turning.world_from_rig(scan.time_ns) @ rig_from_lidar
    x = np.einsum("nij,nj->ni", w[:, :3, :3], scan.points.astype(np.float64)) + w[:, :3, 3]
    face = (x[:, 0] > X_END_M - 1) & (np.abs(x[:, 1]) < 1.5) & (x[:, 2] > 0.5) & (x[:, 2] < 3)
    assert face.sum() > 20
    assert np.abs(x[face, 0] - X_END_M).max() < 1e-4
    x0 = transform_points(turning.world_from_rig(scan.capture_ns) @ rig_from_lidar, scan.points)
    assert np.abs(x0[face, 0] - X_END_M).max() > 0.05
    assert len(np.unique(scan.time_ns)) == turning.cfg.lidar.columns


def test_camera_truth_is_rendered_from_the_pose_at_the_frame_time(turning):
    """Oracle: the end face again, from the camera's depth image unprojected with the moved camera pose."""
    t = 375_000_000
    gt = turning.ground_truth("cam_a", t)
    cam = turning.rig.camera("cam_a")
    moved = cam.with_pose(turning.world_from_rig(t) @ cam.world_from_camera)
    depth = gt.depth.reshape(-1).astype(np.float64)
    x = moved.unproject(cam.pixel_grid(), depth)
    face = (depth > 0) & (x[:, 0] > X_END_M - 1) & (np.abs(x[:, 1]) < 1.5) & (x[:, 2] > 0.5) & (x[:, 2] < 3)
    assert face.sum() > 10
    assert np.abs(x[face, 0] - X_END_M).max() < 1e-4
    frame = turning.camera_frame("cam_a", 3)
    assert frame.capture_ns == turning.frame_time_ns("cam_a", 3)


def test_a_machine_driving_at_zero_speed_sees_what_the_standing_one_sees():
    """The moving code path (per-column casts, boom and lights placed per time) against the standing one."""
    movers = (MoverConfig("p", "person", ((9.0, 0.5), (20.0, 0.5)), 1.4),)
    still = MineDrift(SimConfig(seed=0, movers=movers).with_camera_size(160, 90))
    parked = MineDrift(
        SimConfig(seed=0, movers=movers, drive=DriveConfig(segments=((0.0, 0.0, 0.0),))).with_camera_size(
            160, 90
        )
    )
    a, b = still.lidar_scan(2), parked.lidar_scan(2)
    np.testing.assert_array_equal(a.time_ns, b.time_ns)
    np.testing.assert_allclose(a.points, b.points, atol=1e-5)
    ga, gb = still.ground_truth("cam_b", 80_000_000), parked.ground_truth("cam_b", 80_000_000)
    np.testing.assert_allclose(ga.depth, gb.depth, atol=1e-4)
    assert np.abs(ga.image.astype(int) - gb.image.astype(int)).max() <= 1
    np.testing.assert_array_equal(ga.occluder_mask, gb.occluder_mask)


def test_drive_numbers_are_checked():
    with pytest.raises(SimConfigError, match=r"drive: speed_m_s must be in \[0, 5\]"):
        DriveConfig(segments=((0.0, 6.0, 0.0),))
    with pytest.raises(SimConfigError, match="drive: the first segment must start at 0 s"):
        DriveConfig(segments=((1.0, 1.0, 0.0),))
    with pytest.raises(SimConfigError, match="start_s must increase"):
        DriveConfig(segments=((0.0, 1.0, 0.0), (0.0, 2.0, 0.0)))
    with pytest.raises(SimConfigError, match="finite"):
        DriveConfig(segments=((0.0, float("nan"), 0.0),))
    with pytest.raises(SimConfigError, match="yaw_rate_deg_s"):
        DriveConfig(segments=((0.0, 1.0, 90.0),))


def test_edge_points_are_the_near_side_of_range_jumps():
    r = np.array([10.0, 10.1, 5.0, 5.0, 10.0, 10.0])
    beam = np.zeros(6, np.int16)
    col = np.arange(6, dtype=np.int16)
    assert edge_points(r, beam, col).tolist() == [False, False, True, True, False, False]
    col2 = np.array([0, 1, 2, 3, 5, 6], np.int16)  # a gap between columns 3 and 5: no neighbours
    assert edge_points(r, beam, col2).tolist() == [False, False, True, False, False, False]


def test_compensation_puts_lidar_edges_within_half_a_pixel_at_3_m_s():
    """The issue's case on one frame: 3 m/s turning at 10 deg/s, the camera 25 ms after the lidar faces forward.
    Oracle: each ray's exact surface point seen from the camera's exact pose at the frame time."""
    obstacles = (
        MoverConfig("v", "vehicle", ((16.0, -1.2),), 0.0, (4.5, 2.0, 2.2)),
        MoverConfig("p", "person", ((7.0, 1.5),), 0.0),
    )
    drift = MineDrift(
        SimConfig(seed=0, boom=None, movers=obstacles, drive=DriveConfig(segments=((0.0, 3.0, 10.0),)))
    )
    truth = drift.pose_trajectory(np.arange(0, 5) * 100_000_000)
    r = sim_reprojection(drift, "cam_a", 2, 275_000_000, truth)
    assert r.edge_points > 20
    assert r.edge_after_px <= 0.5 and r.all_after_px <= 0.5, r
    assert r.edge_before_px > 1.0 and r.all_before_px > 1.0, r  # the uncompensated draw is visibly off
    standing = drift.pose_trajectory(np.array([0, 1]))  # a wrong, standing trajectory must not pass
    still = type(standing)(standing.times_ns, np.stack([np.eye(4), np.eye(4)]), "wrong")
    assert sim_reprojection(drift, "cam_a", 2, 275_000_000, still).edge_after_px > 1.0
