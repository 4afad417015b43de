"""Rig matrix, required sync, the convergence optimiser, and the CLI commands end to end."""

import json
import subprocess
import sys

import numpy as np
import pytest

from teleview.geometry import as_transform, rotation_y
from teleview.rig import CameraSpec, Rig, RigError, save_rig
from teleview.sync.design import (
    converged_pair,
    design_rig,
    optimise_convergence,
    pinhole_camera,
    required_sync,
    view_overlap,
)
from teleview.sync.pair import mean_depth_uncertainty
from teleview.sync.rig_matrix import rig_uncertainty_matrix

V, RANGE = 2.8, (0.5, 20.0)


def _rig(n=3, width=40, line_time_ns=0.0):
    base = pinhole_camera("c", width, width * 3 // 4, 60)
    cams = {}
    for i in range(n):
        pose = as_transform(rotation_y(np.radians(-8.0 * (i - 1))), [0.4 * (i - 1), 0, 0])
        m = type(base)(f"cam{i}", base.width, base.height, base.K, world_from_camera=pose)
        cams[m.name] = CameraSpec(m, line_time_ns=line_time_ns)
    return Rig(name="test-rig", cameras=cams)


def test_rig_matrix_is_symmetric_and_matches_pairs():
    rig = _rig()
    offsets = {"cam0": 0.0, "cam1": 0.004, "cam2": 0.012}
    res = rig_uncertainty_matrix(rig, V, exposure_offsets_s=offsets, depth_range_m=RANGE)
    assert np.allclose(res.mean_m, res.mean_m.T, equal_nan=True)
    assert np.all(np.isnan(np.diag(res.mean_m)))
    direct = mean_depth_uncertainty(rig.camera("cam0"), rig.camera("cam2"), V, 0.012, depth_range_m=RANGE)
    assert res.mean_m[0, 2] == pytest.approx(direct.mean_m, rel=1e-12)
    # eq. 5.2 is symmetric: B against A gives the same mean
    back = mean_depth_uncertainty(rig.camera("cam2"), rig.camera("cam0"), V, -0.012, depth_range_m=RANGE)
    assert back.mean_m == pytest.approx(direct.mean_m, rel=1e-9)
    assert res.sync_error_s[1, 2] == pytest.approx(0.008)
    assert len(res.rows()) == 3


def test_rig_with_one_camera_is_an_error():
    rig = _rig(1)
    with pytest.raises(RigError, match="at least two cameras"):
        rig_uncertainty_matrix(rig, V, sync_error_s=0.01)
    with pytest.raises(RigError, match="at least two cameras"):
        design_rig(rig, V, 0.05)
    with pytest.raises(ValueError, match="speed_m_s"):
        rig_uncertainty_matrix(_rig(2), -2.0, sync_error_s=0.01)


def test_required_sync_meets_the_limit_exactly():
    a, b = converged_pair(pinhole_camera("c", 48, 36, 60), 0.5, 0.0)
    req = required_sync(a, b, V, 0.05, depth_range_m=RANGE)
    assert req.bounded and req.statistic == "mean"
    # oracle: the exact mean at the answer is the limit, within the sampling interval's width
    at = mean_depth_uncertainty(a, b, V, req.max_sync_error_s, depth_range_m=RANGE).mean_m
    assert at == pytest.approx(0.05, rel=0.03)
    above = mean_depth_uncertainty(a, b, V, req.max_sync_error_s * 1.2, depth_range_m=RANGE).mean_m
    assert above > 0.05
    p95 = required_sync(a, b, V, 0.05, percentile=95, depth_range_m=RANGE)
    assert p95.max_sync_error_s < req.max_sync_error_s
    # twice the speed needs (about) half the sync error: Δd depends on v·Δt only
    fast = required_sync(a, b, 2 * V, 0.05, depth_range_m=RANGE)
    assert fast.max_sync_error_s == pytest.approx(req.max_sync_error_s / 2, rel=0.01)


def test_required_sync_with_rolling_shutter_and_unbounded():
    rig = _rig(2, line_time_ns=20_000.0)
    a, b = rig.cameras["cam0"], rig.cameras["cam1"]
    req = required_sync(a, b, V, 0.05, depth_range_m=RANGE, samples=4000)
    glob = required_sync(a, b, V, 0.05, depth_range_m=RANGE, samples=4000, rolling_shutter=False)
    assert req.bounded and glob.bounded and req.max_sync_error_s > 0
    huge = required_sync(a, b, 0.01, 5.0, depth_range_m=RANGE, samples=2000)
    assert not huge.bounded and huge.max_sync_error_s == pytest.approx(0.1)
    with pytest.raises(ValueError, match="max_uncertainty_m"):
        required_sync(a, b, V, 0.0)


def test_view_overlap_of_a_parallel_pair_is_the_disparity_share():
    # parallel pair: a point at depth Z shifts by f·B/Z pixels, so B sees 1 - f·B/(Z·W) of A's columns
    cam = pinhole_camera("c", 160, 120, 60)
    a, b = converged_pair(cam, 0.5, 0.0)
    z = 4.0
    expected = 1 - cam.fx * 0.5 / (z * cam.width)
    assert view_overlap(a, b, z, step_px=1) == pytest.approx(expected, abs=2 / cam.width)


def test_optimise_convergence_respects_the_overlap():
    cam = pinhole_camera("c", 32, 24, 60)
    res = optimise_convergence(
        cam, speed_m_s=V, sync_error_s=0.02, min_overlap=0.6, overlap_depth_m=5.0,
        convergence_deg=[0, 10, 20, 30, 40], depth_range_m=RANGE,
    )  # fmt: skip
    feasible = [r for r in res.table if r["overlap"] >= 0.6]
    assert res.overlap >= 0.6
    assert res.mean_m == min(r["mean_uncertainty_m"] for r in feasible)
    parallel = next(r for r in res.table if r["convergence_deg"] == 0)
    assert res.mean_m < parallel["mean_uncertainty_m"]  # converging helps (Paper II)
    with pytest.raises(ValueError, match="no arrangement reaches overlap"):
        optimise_convergence(cam, speed_m_s=V, sync_error_s=0.02, min_overlap=1.0, overlap_depth_m=0.3,
                             convergence_deg=[0, 40])  # fmt: skip


def _cli(*args, timeout=300):
    return subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", "sync", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
    )


def test_cli_design_on_a_rig_toml(tmp_path):
    path = save_rig(_rig(2, width=48), tmp_path / "rig.toml")
    out = tmp_path / "design.json"
    proc = _cli("design", "--rig", str(path), "--speed", "2.8", "--max-uncertainty", "0.05", "--percentile", "95",
                "--samples", "4000", "--json", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    assert "cam0 - cam1" in proc.stdout
    (row,) = json.loads(out.read_text())["pairs"]
    assert row["bounded"] and 0 < row["required_sync_ms"] < 100
    assert {a["statistic"] for a in row["answers"]} == {"mean", "p95"}


def test_cli_design_bad_input(tmp_path):
    one = save_rig(_rig(1), tmp_path / "one.toml")
    proc = _cli("design", "--rig", str(one), "--speed", "2.8", "--max-uncertainty", "0.05")
    assert proc.returncode == 2 and "at least two cameras" in proc.stderr
    proc = _cli("design", "--rig", str(tmp_path / "two.toml"), "--speed", "2.8", "--max-uncertainty", "0.05")
    assert proc.returncode == 2 and "not found" in proc.stderr
    two = save_rig(_rig(2), tmp_path / "two.toml")
    proc = _cli("design", "--rig", str(two), "--speed", "-1", "--max-uncertainty", "0.05")
    assert proc.returncode == 2 and "--speed" in proc.stderr


def test_cli_from_timestamps_kitti(data_dir, tmp_path):
    out = tmp_path / "ts.json"
    proc = _cli("from-timestamps", str(data_dir / "kitti/raw_2011_09_26_drive_0001_timestamps"), "--rig",
                str(data_dir / "kitti/raw_2011_09_26_calib"), "--streams", "image_02,image_03,velodyne_points",
                "--resolution-scale", "0.25", "--json", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(out.read_text())
    pairs = {tuple(r["sensors"]): r for r in rep["pairs"]}
    # the pixels Δd was computed at are named: a quarter of KITTI's rectified 1242x375, rounded
    assert pairs[("cam2", "cam3")]["effect"]["resolution_px"] == ["310x94", "310x94"]
    assert "310x94" in proc.stdout
    assert pairs[("cam2", "cam3")]["sync"]["mean_abs_ms"] == pytest.approx(0.55, abs=0.01)
    assert pairs[("cam2", "velodyne")]["sync"]["mean_abs_ms"] == pytest.approx(10.5, abs=0.05)
    proc = _cli("from-timestamps", str(tmp_path / "missing"))
    assert proc.returncode == 2 and "no such timestamp folder" in proc.stderr


def test_cli_figure_reproduces_the_findings(tmp_path, artifacts_dir):
    import csv
    import shutil

    proc = _cli("figure", "--out", str(tmp_path), "--width", "32")
    assert proc.returncode == 0, proc.stderr
    for name in ("dd_vs_dt", "dd_vs_convergence", "principal_vs_all"):
        for ext in ("png", "svg", "csv"):
            assert (tmp_path / f"{name}.{ext}").stat().st_size > 0
        shutil.copy(tmp_path / f"{name}.png", artifacts_dir / f"sync_{name}.png")
    rows = list(csv.DictReader((tmp_path / "dd_vs_dt.csv").open()))
    get = {(r["arrangement"], float(r["speed_m_s"]), float(r["sync_error_ms"])): float(r["mean_uncertainty_m"])
           for r in rows}  # fmt: skip
    assert get[("parallel", 2.8, 25.0)] > get[("converged", 2.8, 25.0)]
    assert get[("converged", 2.8, 25.0)] == pytest.approx(2 * get[("converged", 2.8, 12.5)], rel=0.1)
    conv = list(csv.DictReader((tmp_path / "dd_vs_convergence.csv").open()))
    at = {
        float(r["convergence_deg"]): float(r["mean_uncertainty_m"])
        for r in conv
        if float(r["speed_m_s"]) == 2.8
    }
    assert at[40.0] < at[0.0]
    proc = _cli("figure", "--out", str(tmp_path), "--width", "30")
    assert proc.returncode == 2 and "multiple of 4" in proc.stderr


def test_cli_optimise(tmp_path):
    proc = _cli("optimise", "--width", "32", "--step", "10", "--min-overlap", "0.6", "--sync-ms", "20")
    assert proc.returncode == 0, proc.stderr
    assert "best" in proc.stdout
    proc = _cli("optimise", "--width", "32", "--step", "20", "--min-overlap", "1.0", "--overlap-depth", "0.3")
    assert proc.returncode == 2 and "no arrangement reaches overlap" in proc.stderr


def test_cli_from_timestamps_with_a_moving_machine_reports_the_compensated_residual(data_dir, tmp_path):
    """KITTI's car at 9.3 m/s: without compensation a static point moves v |Δt| between camera and lidar (the
    oracle: 9.3 m/s times the measured |Δt|); with the ego-motion known to 1.2 % what is left is 1.2 % of that. The
    camera pair's Δd from the rig's own motion falls too (the same eq. 5.2 model at the residual speed)."""
    out = tmp_path / "ts.json"
    proc = _cli("from-timestamps", str(data_dir / "kitti/raw_2011_09_26_drive_0001_timestamps"), "--rig",
                str(data_dir / "kitti/raw_2011_09_26_calib"), "--streams", "image_02,image_03,velodyne_points",
                "--resolution-scale", "0.25", "--precision", "0.3", "--machine-speed", "9.3", "--json", str(out))  # fmt: skip
    assert proc.returncode == 0, proc.stderr
    rep = json.loads(out.read_text())
    assert rep["machine_speed_m_s"] == 9.3 and rep["motion_error"] == pytest.approx(0.012)
    pairs = {tuple(r["sensors"]): r for r in rep["pairs"]}
    lid = pairs[("cam2", "velodyne")]
    e = lid["ego_motion"]["at_mean_abs"]
    assert e["uncompensated_m"] == pytest.approx(9.3 * lid["sync"]["mean_abs_ms"] * 1e-3)
    assert e["compensated_m"] == pytest.approx(0.012 * e["uncompensated_m"])
    cams = pairs[("cam2", "cam3")]["ego_motion"]["at_p95_abs"]
    assert 0 < cams["compensated_m"] < 0.05 * cams["uncompensated_m"]
    assert "compensated" in proc.stdout and "machine moving at 9.3 m/s" in proc.stdout
    bad = _cli("from-timestamps", str(data_dir / "kitti/raw_2011_09_26_drive_0001_timestamps"), "--motion-error", "2")
    assert bad.returncode == 2 and "--motion-error must be 0 to 1" in bad.stderr
