"""Rig-constrained bundle adjustment of feature tracks (the refinement after targetless mapping). Oracle: the
simulated dolly's exact ground truth (teleview.calibration.simulate), scored by the thesis's identity-constraint
assessment (assessment.assess_grid)."""

from __future__ import annotations

import numpy as np
import pytest

from teleview.calibration.assessment import GridEstimate, assess_grid, estimate_from_cameras
from teleview.calibration.models import param_names, params_from_camera
from teleview.calibration.simulate import DollyConfig, simulate_dolly
from teleview.calibration.track_bundle import Tracks, bundle_adjust_tracks
from teleview.geometry import as_transform, rotation_from_rvec


def _dolly_tracks(rng, noise_px=0.3, n_points=3000):
    """Scene points 1.8-4 m ahead of the dolly (where the rendered scene's panels and wall are) seen by the 15
    views with pixel noise; views in grid order (camera, position)."""
    cfg = DollyConfig()
    data = simulate_dolly(cfg)
    keys = sorted(data.world_from_camera)
    cams = [data.cameras[c].with_pose(data.world_from_camera[(c, p)]) for c, p in keys]
    pts = np.column_stack(
        [rng.uniform(-1.6, 2.0, n_points), rng.uniform(1.8, 4.0, n_points), rng.uniform(-1.3, 1.0, n_points)]
    )
    view, point, pixels = [], [], []
    for v, cam in enumerate(cams):
        px, depth = cam.project(pts)
        seen = np.flatnonzero((depth > 0) & cam.in_image(px, 2.0))
        view.append(np.full(len(seen), v))
        point.append(seen)
        pixels.append(px[seen] + rng.normal(0, noise_px, (len(seen), 2)))
    tracks = Tracks(np.concatenate(view), np.concatenate(point), np.concatenate(pixels))
    return cfg, data, keys, cams, pts, tracks


def _perturbed_start(rng, cams, pts):
    """What SfM hands over: every view's own intrinsics and pose, each a little off (focal 0.5 %, principal
    point 2 px, distortion 0.01, pose 2 mm / 0.1 degree), points 1 cm off."""
    out = []
    for cam in cams:
        k = cam.K.copy()
        k[0, 0] *= 1 + rng.normal(0, 0.005)
        k[1, 1] *= 1 + rng.normal(0, 0.005)
        k[:2, 2] += rng.normal(0, 2.0, 2)
        d = cam.dist.copy()
        d[:2] += rng.normal(0, 0.01, 2)
        d[4] = 0.0  # the SfM camera model (COLMAP OPENCV) has no k3
        pose = as_transform(rotation_from_rvec(rng.normal(0, np.radians(0.1), 3)), rng.normal(0, 0.002, 3))
        out.append(cam.__class__(cam.name, cam.width, cam.height, k, d, cam.world_from_camera @ pose))
    return out, pts + rng.normal(0, 0.01, pts.shape)


def test_rig_constraint_reduces_the_identity_constraint_error_of_tracks(rng):
    """The rig-constrained solve, started from an SfM-like per-view result (every view its own intrinsics and
    pose, each a little off, as the unconstrained targetless calibration hands it over), holds the identity
    constraints by construction and comes closer to the truth on what can fail: the camera distances down the
    columns and along the rows against the known spacings, and the rotations between the rigid cameras. The start
    here is rougher than COLMAP's (column distance MSE about 12 mm^2 against 0.26); on the real pycolmap run
    (benchmarks/results/calib_targetless.json) the same solve takes the column distance MSE from 0.26 to
    0.00085 mm^2 and the row distance MSE from 0.0025 to 0.00062 mm^2."""
    cfg, data, keys, cams, pts, tracks = _dolly_tracks(rng, noise_px=0.2, n_points=2000)
    start, start_pts = _perturbed_start(rng, cams, pts)
    a, b = keys.index((0, 0)), keys.index((0, 4))
    truth = GridEstimate(
        "truth",
        param_names("pinhole5"),
        {(c, p): params_from_camera(data.cameras[c], "pinhole5") for c, p in keys},
        data.world_from_camera,
    )

    def assess(cameras, label):
        named = {f"cam{c}@pos{p}": cam for (c, p), cam in zip(keys, cameras, strict=True)}
        return assess_grid(
            estimate_from_cameras(named, 3, 5, label), 3, 5, cfg.camera_spacing_m, cfg.dolly_step_m, truth
        ).summary()

    held = bundle_adjust_tracks(
        tracks,
        np.array([c for c, _ in keys]),
        np.array([p for _, p in keys]),
        start,
        start_pts,
        rig=True,
        known_distance=(a, b, 4 * cfg.dolly_step_m),  # the dolly travel: the known distance for scale
        model="pinhole5",
    )
    f, h = assess(start, "unconstrained"), assess(held.cameras, "rig")
    # it fits the 0.2 px noise (RMS of 2-D noise: 0.2 * sqrt(2) = 0.28 px)
    assert held.rms_px < 0.3
    # what the truth obeys holds by construction: one intrinsic set per row, one rotation down a column
    assert max(max(v) for v in f["intrinsic_row_std"].values()) > 1.0  # the start spreads (px)
    assert max(max(v) for v in h["intrinsic_row_std"].values()) < 1e-9
    assert f["column_rotation_spread_max_deg"] > 0.05 and h["column_rotation_spread_max_deg"] < 1e-9
    # and what can fail: distances against the known spacings, and the errors against the truth
    assert h["column_distance_mse_mm2"] < 0.5 * f["column_distance_mse_mm2"]
    assert h["row_distance_mse_mm2"] < 0.5 * f["row_distance_mse_mm2"]
    assert h["truth"]["column_distance_rel_error"] < f["truth"]["column_distance_rel_error"]
    assert h["truth"]["column_rotation_error_deg"] < f["truth"]["column_rotation_error_deg"]
    assert h["truth"]["centre_error_m"] < f["truth"]["centre_error_m"]


def test_track_bundle_rejects_mismatched_input(rng):
    with pytest.raises(ValueError, match="same \\(M\\) observations"):
        Tracks(np.zeros(3, int), np.zeros(2, int), np.zeros((3, 2)))
    cfg, data, keys, cams, pts, tracks = _dolly_tracks(rng, n_points=200)
    with pytest.raises(ValueError, match="15 start cameras but 14 camera"):
        bundle_adjust_tracks(tracks, np.zeros(14, int), np.zeros(15, int), cams, pts)
