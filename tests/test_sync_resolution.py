"""Δd depends on the pixel grid, and every answer says which grid: the figure's discretisation check against brute
force at both resolutions, sync design's pixels and progress, and from-timestamps' --resolution-scale (the old
--scale, whose help called it a speed option, is gone).

Oracles: brute_force_mean_depth_uncertainty (every pixel pair through the literal eq. 5.1 in numpy)."""

from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from teleview.geometry import as_transform
from teleview.rig import CameraSpec, Rig, save_rig
from teleview.sync.design import pinhole_camera, required_sync
from teleview.sync.figures import FigureSetup, discretisation
from teleview.sync.pair import brute_force_mean_depth_uncertainty


def _cli(*args):
    return subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", "sync", *args],
        capture_output=True,
        text=True,
        timeout=300,
    )


def test_discretisation_matches_brute_force_at_both_resolutions():
    setup = FigureSetup(width=24, height=18)
    rows = {r["arrangement"]: r for r in discretisation(setup)}
    for label, phi in (("parallel", 0.0), ("converged", setup.converged_deg)):
        r = rows[label]
        assert (r["resolution"], r["half_resolution"]) == ("24x18", "12x9")
        for (w, h), key in (((24, 18), "mean_uncertainty_m"), ((12, 9), "half_resolution_mean_m")):
            a, b = FigureSetup(width=w, height=h).pair(phi)
            ref = brute_force_mean_depth_uncertainty(a, b, 2.8, 0.025, depth_range_m=setup.depth_range_m)
            assert r[key] == pytest.approx(ref.mean_m, rel=1e-12)
        assert r["relative_change"] == pytest.approx(
            (r["half_resolution_mean_m"] - r["mean_uncertainty_m"]) / r["mean_uncertainty_m"]
        )
    # the grid matters for the parallel pair: the coarse grid's answer is not the fine one's
    assert abs(rows["parallel"]["relative_change"]) > 0.01


def test_required_sync_reports_progress_per_sample():
    cam = pinhole_camera("c", 40, 30, 60)
    a = CameraSpec(cam)
    b = CameraSpec(type(cam)("d", 40, 30, cam.K, world_from_camera=as_transform(None, [0.5, 0, 0])))
    steps = []
    r = required_sync(a, b, 2.8, 0.05, samples=4000, on_step=lambda k, dt: steps.append((k, dt)))
    assert [k for k, _ in steps] == list(range(1, r.evaluations + 1))
    assert all(0 < dt <= 0.1 for _, dt in steps)


def test_cli_design_names_the_pixels(tmp_path):
    cam = pinhole_camera("c", 40, 30, 60)
    cams = {
        "left": CameraSpec(type(cam)("left", 40, 30, cam.K)),
        "right": CameraSpec(
            type(cam)("right", 40, 30, cam.K, world_from_camera=as_transform(None, [0.5, 0, 0]))
        ),
    }
    rig = save_rig(Rig(name="pair", cameras=cams), tmp_path / "rig.toml")
    proc = _cli(
        "design", "--rig", str(rig), "--speed", "2.8", "--max-uncertainty", "0.05", "--samples", "2000"
    )
    assert proc.returncode == 0, proc.stderr
    assert "40x30" in proc.stdout and "each camera's own pixels" in proc.stdout


def test_from_timestamps_says_resolution_scale_not_speed(data_dir):
    proc = _cli("from-timestamps", "--help")
    assert "--resolution-scale" in proc.stdout and "faster below 1" not in proc.stdout
    ts = str(data_dir / "kitti/raw_2011_09_26_drive_0001_timestamps")
    proc = _cli("from-timestamps", ts, "--scale", "0.5")
    assert proc.returncode == 2 and "--scale" in proc.stderr
    proc = _cli("from-timestamps", ts, "--resolution-scale", "0")
    assert proc.returncode == 2 and "--resolution-scale" in proc.stderr


@pytest.mark.parametrize("width", [16, 32])
def test_the_mean_changes_with_resolution_as_the_figure_says(width):
    """The figure's number at 25 ms and 2.8 m/s is the exact mean at its own grid: brute force agrees."""
    setup = FigureSetup(width=width, height=width * 3 // 4)
    a, b = setup.pair(0.0)
    ref = brute_force_mean_depth_uncertainty(a, b, 2.8, 0.025, depth_range_m=setup.depth_range_m).mean_m
    got = {r["arrangement"]: r for r in discretisation(setup)}["parallel"]["mean_uncertainty_m"]
    assert got == pytest.approx(ref, rel=1e-12) and np.isfinite(got)
