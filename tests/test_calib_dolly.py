"""The thesis's dolly experiment (Paper I) in simulation: 3 cameras in a vertical column x 5 dolly positions,
12 board placements, 0.2 px corner noise; the exact ground truth is the oracle. cv2.projectPoints checks the
simulated corners."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from teleview.calibration.assessment import GridEstimate, assess_grid, box_plots, estimate_from_calibration
from teleview.calibration.calibrate import calibrate_rig
from teleview.calibration.models import param_names, params_from_camera
from teleview.calibration.simulate import simulate_dolly
from teleview.geometry import invert, rvec_from_rotation


@pytest.fixture(scope="module")
def dolly():
    data = simulate_dolly()
    cfg = data.config
    truth = GridEstimate(
        "truth",
        param_names("pinhole5"),
        {
            (c, p): params_from_camera(data.cameras[c], "pinhole5")
            for c in range(cfg.n_cameras)
            for p in range(cfg.n_positions)
        },
        data.world_from_camera,
    )
    out = {}
    for rig, label in ((False, "every view alone"), (True, "rig-constrained")):
        cal = calibrate_rig(data.views(rig), data.image_sizes(rig), model="pinhole5")
        est = estimate_from_calibration(cal, cfg.n_cameras, cfg.n_positions, rig, label)
        out[rig] = (
            cal,
            assess_grid(est, cfg.n_cameras, cfg.n_positions, cfg.camera_spacing_m, cfg.dolly_step_m, truth),
        )
    return data, out


def test_simulated_corners_agree_with_opencv(dolly):
    data, _ = dolly
    (c, p, f), (obj, px) = next(iter(data.observations.items()))
    cam_from_board = invert(data.world_from_camera[(c, p)]) @ data.world_from_board[f]
    cam = data.cameras[c]
    ref, _ = cv2.projectPoints(
        obj, rvec_from_rotation(cam_from_board[:3, :3]), cam_from_board[:3, 3], cam.K, cam.dist
    )
    # the simulated pixels are the exact projection plus 0.2 px noise
    resid = px - ref.reshape(-1, 2)
    assert 0.15 < resid.std() < 0.25 and abs(resid.mean()) < 0.05


def test_rig_constrained_solve_meets_the_ground_truth_targets(dolly):
    _, out = dolly
    cal, a = out[True]
    assert max(cal.rms_px.values()) < 0.32
    t = a.truth
    # camera-centre distances down the columns within 0.1 % of the truth
    assert np.max(np.abs(t["column_distance_rel_error"])) < 1e-3
    # rotations between the rigid cameras within 0.05 degrees
    assert np.max(t["column_rotation_error_deg"]) < 0.05
    # focal lengths within 0.1 %
    assert np.max(np.abs(t["focal_rel_error"])) < 1e-3


def test_every_view_alone_focal_within_a_tenth_of_a_percent(dolly):
    _, out = dolly
    _, a = out[False]
    assert np.max(np.abs(a.truth["focal_rel_error"])) < 1e-3
    # identity constraints are broken by the independent solve: intrinsics differ along rows
    assert np.all(a.intrinsic_row_std["fx"] > 0.01)


def test_rig_constraint_at_least_halves_the_identity_constraint_spread(dolly):
    _, out = dolly
    free, rig = out[False][1], out[True][1]
    assert rig.column_distance_mse_m2 <= 0.5 * free.column_distance_mse_m2
    assert rig.row_distance_mse_m2 <= 0.5 * free.row_distance_mse_m2
    assert np.mean(rig.row_rotation_deg) <= 0.5 * np.mean(free.row_rotation_deg)
    assert np.mean(rig.truth["centre_error_m"]) <= 0.5 * np.mean(free.truth["centre_error_m"])


def test_box_plots_are_written(dolly, artifacts_dir):
    _, out = dolly
    for suffix in ("png", "svg"):
        path = artifacts_dir / f"calib_dolly_boxplots.{suffix}"
        box_plots([out[False][1], out[True][1]], path)
        assert path.stat().st_size > 10_000


def test_the_dolly_assessment_reports_each_step_and_scores_both_target_based_calibrations():
    """calibration.dolly_assessment.assess_dolly, target-based only (seconds): one progress line per step, and
    the rig-constrained calibration closer to the identity constraints than every view alone (the thesis's
    Paper I finding; oracle: the dolly's exact cameras, scored by assess_grid)."""
    from teleview.calibration.dolly_assessment import assess_dolly, steps
    from teleview.calibration.models import lens_model
    from teleview.calibration.simulate import DollyConfig

    lines: list[str] = []
    results = assess_dolly(DollyConfig(noise_px=0.2, n_placements=4), lens_model("pinhole5"), True, None, lines.append)
    assert [ln.split(" ", 1)[0] for ln in lines] == [f"[{k}/{steps(True)}]" for k in (1, 2, 3)]
    alone, rig = (a.summary() for a in results)
    assert alone["method"] == "every view alone" and rig["method"] == "rig-constrained"
    assert rig["column_distance_mse_mm2"] < alone["column_distance_mse_mm2"]
