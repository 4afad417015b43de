"""Lidar odometry (kiss-icp) against KITTI's poses, the drift measure, the KITTI pose reader and EgoMotion."""

from __future__ import annotations

import numpy as np
import pytest

from teleview.geometry import as_transform, rotation_z
from teleview.motion import EgoMotion, Trajectory, scan_poses
from teleview.motion.evaluate import (
    kitti_lidar_positions,
    kitti_vertical_correction,
    read_kitti_poses,
    run_kitti_odometry,
    translation_drift,
)
from teleview.sensors import Scan, SensorDataError


@pytest.mark.data
@pytest.mark.slow
def test_kiss_icp_on_the_kitti_sequence_stays_within_two_percent_of_its_poses(data_dir):
    """Reference: the sequence's own poses (KITTI's GPS/IMU ground truth). Measured here: 1.2 % of 6.69 m, all of
    it along the track; the bound is 2 % so a registration that slips (several % per scan) fails."""
    run = run_kitti_odometry(data_dir / "kitti" / "lidar_sequence")
    d = run.drift
    assert d.frames == 10
    assert d.distance_m == pytest.approx(6.687, abs=0.01)
    assert d.drift_pct < 2.0, d
    assert abs(d.path_length_error_pct) < 2.0, d
    # a car at about 7 m/s: every step between 0.6 and 0.9 m
    steps = np.linalg.norm(np.diff(run.world_from_lidar[:, :3, 3], axis=0), axis=1)
    assert np.all((steps > 0.6) & (steps < 0.9)), steps
    assert len(run.scan_ms) == 10 and all(t > 0 for t in run.scan_ms)


def test_drift_measure_sees_a_scale_error_and_a_heading_error_even_with_the_rotation_fitted():
    """Oracle: a straight-then-curved path by hand; a 5 % longer estimate drifts 5 %; a rotated copy drifts 0 %
    only when the rotation is fitted."""
    s = np.linspace(0, 1, 11)
    ref = np.column_stack([10 * s, 0.8 * s**2, 0.1 * s])
    d = translation_drift(ref * 1.05, ref, fit_rotation=True)
    assert d.drift_pct == pytest.approx(5.0 * np.linalg.norm(ref[-1]) / d.distance_m, rel=1e-9)
    assert d.path_length_error_pct == pytest.approx(5.0, rel=1e-6)
    rot = rotation_z(0.3)
    assert translation_drift(ref @ rot.T, ref, fit_rotation=True).drift_pct < 1e-9
    assert translation_drift(ref @ rot.T, ref).drift_pct > 10
    # a lateral drift that grows along the path is not fitted away
    bent = ref + np.column_stack([0 * s, 0.3 * s**3, 0 * s])
    assert translation_drift(bent, ref, fit_rotation=True).drift_pct > 0.5


def test_kitti_lever_arm_moves_lidar_positions_only_when_the_car_turns():
    """Oracle: lidar_k = inv(X) cam_k X by matrix product, for a camera that drives 5 m and turns 10 degrees."""
    lever = np.array([-0.01, -0.07, -0.27])
    x = as_transform(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], float), lever)  # camera_from_velodyne
    cam = np.stack([np.eye(4), as_transform(rotation_z(0.0), [0, 0, 2.0]), np.eye(4)])
    cam[2, :3, :3] = np.array([[np.cos(0.17), 0, np.sin(0.17)], [0, 1, 0], [-np.sin(0.17), 0, np.cos(0.17)]])
    cam[2, :3, 3] = [0.4, 0.0, 5.0]
    lidar = np.array([np.linalg.inv(x) @ c @ x for c in cam])
    got = kitti_lidar_positions(cam, lever)
    np.testing.assert_allclose(got, lidar[:, :3, 3] @ x[:3, :3].T, atol=1e-12)


def test_kitti_vertical_correction_turns_points_up_by_its_angle():
    p = np.array([[10.0, 0, 0], [0, -20.0, 1.0]])
    q = kitti_vertical_correction(p, 1.0)
    np.testing.assert_allclose(np.linalg.norm(q, axis=1), np.linalg.norm(p, axis=1))
    elev = np.degrees(np.arcsin(q[:, 2] / np.linalg.norm(q, axis=1)))
    np.testing.assert_allclose(elev - np.degrees(np.arcsin(p[:, 2] / np.linalg.norm(p, axis=1))), 1.0)


def test_kitti_poses_reader_takes_a_file_or_a_folder_and_names_bad_lines(tmp_path):
    f = tmp_path / "00.txt"
    f.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 2\n")
    poses = read_kitti_poses(f)
    assert poses.shape == (2, 4, 4) and poses[1, 2, 3] == 2.0
    d = tmp_path / "poses"
    d.mkdir()
    for k in (0, 1, 10, 2):
        (d / f"{k}.txt").write_text(f"1 0 0 0 0 1 0 0 0 0 1 {k}\n")
    assert read_kitti_poses(d)[:, 2, 3].tolist() == [0, 1, 2, 10]
    bad = tmp_path / "bad.txt"
    bad.write_text("1 0 0 0 0 1 0 0 0 0 1 0\n1 2 3\n")
    with pytest.raises(SensorDataError, match=r"bad\.txt: line 2: expected 12"):
        read_kitti_poses(bad)


def _box_room_scan(seq: int, x_m: float) -> Scan:
    """Points on the walls of a 40 x 30 m room with pillars, seen from (x_m, 0): a scene ICP can lock onto."""
    rng = np.random.default_rng(seq)
    pts = []
    for y in np.linspace(-15, 15, 300):
        pts += [[-20, y, z] for z in (0.0, 1.0, 2.0)] + [[20, y, z] for z in (0.0, 1.0, 2.0)]
    for x in np.linspace(-20, 20, 400):
        pts += [[x, -15, z] for z in (0.0, 1.0, 2.0)] + [[x, 15, z] for z in (0.0, 1.0, 2.0)]
    for cx, cy in ((5, 4), (-8, -6), (12, -9), (-3, 9)):
        a = np.linspace(0, 2 * np.pi, 60)
        pts += [[cx + 0.5 * np.cos(t), cy + 0.5 * np.sin(t), z] for t in a for z in (0.0, 1.0, 2.0)]
    p = np.asarray(pts, float) - [x_m, 0, 0]
    p += rng.normal(0, 0.005, p.shape)
    return Scan(p.astype(np.float32), "lidar", seq * 100_000_000, seq)


def test_ego_motion_prefers_the_pose_stream_and_falls_back_to_odometry():
    """Oracle: the room scans are taken 0.3 m apart along x; odometry recovers the steps; given a pose stream,
    EgoMotion uses it and never runs odometry."""
    scans = [_box_room_scan(k, 0.3 * k) for k in range(5)]
    traj = scan_poses(scans)
    assert traj.source.startswith("lidar odometry")
    np.testing.assert_allclose(traj.world_from_rig[:, 0, 3], 0.3 * np.arange(5), atol=0.02)
    np.testing.assert_allclose(traj.world_from_rig[:, 1:3, 3], 0, atol=0.02)
    truth = Trajectory(
        np.arange(5) * 100_000_000,
        np.stack([as_transform(None, [0.3 * k, 0, 0]) for k in range(5)]),
        "sim truth",
    )
    ego = EgoMotion(poses=truth)
    assert ego.source == "sim truth" and ego.odometry is None
    np.testing.assert_allclose(ego.add_scan(scans[2])[:3, 3], [0.6, 0, 0], atol=1e-12)
    live = EgoMotion(np.eye(4), history_s=0.25)
    for s in scans:
        live.add_scan(s)
    assert live.source.startswith("lidar odometry") and live.failed_scans == 0
    assert len(live.trajectory) == 3  # only the last 0.25 s (and at least two poses) are kept
