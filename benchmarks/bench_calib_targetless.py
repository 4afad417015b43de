"""Target-based against targetless calibration on the simulated dolly (the thesis's comparison, Fig. 5.4).

The dolly's 15 views (3 cameras x 5 positions, 1280x800) are rendered looking at a textured scene and calibrated
with pycolmap (SIFT, exhaustive matching, incremental mapping, one camera per view, scale from the known dolly
travel), once with COLMAP's features and default mapping schedule (the baseline), once with COLMAP's features and the fast
schedule, and once with OpenCV's SIFT and the fast schedule (the default) followed by the rig-constrained bundle
adjustment of the tracks (targetless.calibrate_targetless(grid=...)); the same views of the board are calibrated target-based as 15 cameras and rig-constrained. All three are
scored against the identity constraints and the ground truth; box plots go to results/calib_methods_boxplots.png.

    python benchmarks/bench_calib_targetless.py   -> results/calib_targetless.json
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, write  # noqa: E402


def main() -> None:
    from teleview.calibration.assessment import (
        GridEstimate,
        assess_grid,
        box_plots,
        estimate_from_calibration,
        estimate_from_cameras,
    )
    from teleview.calibration.calibrate import calibrate_rig
    from teleview.calibration.models import param_names, params_from_camera
    from teleview.calibration.simulate import DollyConfig, simulate_dolly
    from teleview.calibration.targetless import calibrate_targetless, render_dolly

    cfg = DollyConfig()
    data = simulate_dolly(cfg)
    truth = GridEstimate(
        "truth",
        param_names("pinhole5"),
        {(c, p): params_from_camera(data.cameras[c], "pinhole5") for c in range(3) for p in range(5)},
        data.world_from_camera,
    )
    assessed, timing = [], {}
    for rig, label in ((False, "target, every view alone"), (True, "target, rig-constrained")):
        t0 = time.perf_counter()
        cal = calibrate_rig(data.views(rig), data.image_sizes(rig), model="pinhole5")
        timing[label] = time.perf_counter() - t0
        assessed.append(
            assess_grid(
                estimate_from_calibration(cal, 3, 5, rig, label),
                3,
                5,
                cfg.camera_spacing_m,
                cfg.dolly_step_m,
                truth,
            )
        )
    import os

    load_before = os.getloadavg()
    grid = {f"cam{c}@pos{p}": (c, p) for c in range(cfg.n_cameras) for p in range(cfg.n_positions)}
    known = ("cam0@pos0", f"cam0@pos{cfg.n_positions - 1}", (cfg.n_positions - 1) * cfg.dolly_step_m)
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        paths = render_dolly(data, Path(tmp) / "images")
        timing["render_15_views"] = time.perf_counter() - t0
        # baseline: COLMAP's default mapping schedule (the earlier run's settings), then the fast schedule with
        # the rig constraint afterwards, on the same images in the same run
        t0 = time.perf_counter()
        base = calibrate_targetless(
            paths, Path(tmp) / "colmap_base", known, features="colmap", fast_mapping=False
        )
        timing["targetless_sfm_15_views_baseline"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        mid = calibrate_targetless(
            paths, Path(tmp) / "colmap_mid", known, features="colmap", fast_mapping=True
        )
        timing["targetless_sfm_15_views_colmap_features_fast_mapping"] = time.perf_counter() - t0
        t0 = time.perf_counter()
        res = calibrate_targetless(paths, Path(tmp) / "colmap_fast", known, grid=grid)
        timing["targetless_15_views_fast_with_rig"] = time.perf_counter() - t0
    sfm = ("features", "matching", "mapping")
    timing["targetless_sfm_15_views_fast"] = sum(res.timing_s[k] for k in sfm)
    stages = {"baseline": base.timing_s, "colmap_features_fast_mapping": mid.timing_s, "fast": res.timing_s}
    stages_cpu = {"baseline": base.cpu_s, "colmap_features_fast_mapping": mid.cpu_s, "fast": res.cpu_s}
    cpu_ratio = sum(base.cpu_s[k] for k in sfm) / sum(res.cpu_s[k] for k in sfm)
    for label, cams in (
        ("targetless (SfM), COLMAP features, default schedule", base.cameras),
        ("targetless (SfM), COLMAP features, fast schedule", mid.cameras),
        ("targetless (SfM), OpenCV features, fast schedule", res.sfm_cameras),
        ("targetless, rig-constrained", res.cameras),
    ):
        assessed.append(
            assess_grid(
                estimate_from_cameras(cams, 3, 5, label),
                3,
                5,
                cfg.camera_spacing_m,
                cfg.dolly_step_m,
                truth,
            )
        )
    box_plots(assessed, RESULTS / "calib_methods_boxplots.png")
    payload = {
        "environment": environment(("numpy", "scipy", "opencv-contrib-python-headless", "pycolmap")),
        "timing_s": timing,
        "stage_timing_s": stages,
        "stage_cpu_s": stages_cpu,
        "speedup_sfm_cpu": cpu_ratio,
        "load_average_after": list(os.getloadavg()),
        "load_average_before": list(load_before),
        "goal_targetless_s": 60.0,
        "speedup_sfm": timing["targetless_sfm_15_views_baseline"] / timing["targetless_sfm_15_views_fast"],
        "targetless_registered": len(res.cameras),
        "targetless_reprojection_px": res.mean_reprojection_error_px,
        "rig_constrained_rms_px": res.rig_rms_px,
        "methods": [a.summary() for a in assessed],
    }
    print(timing)
    for m in payload["methods"]:
        print(m["method"], m["column_distance_mse_mm2"], m["row_distance_mse_mm2"], m["truth"])
    print("wrote", write("calib_targetless", payload))


if __name__ == "__main__":
    main()
