"""Calibration benchmark (issue 7): every figure quoted for teleview.calibration.

- stereo: the OpenCV stereo chessboard set (26 images): detection + joint calibration time against OpenCV's classic
  pipeline (findChessboardCorners + cornerSubPix + calibrateCamera x 2 + stereoCalibrate) in the same run; RMS,
  intrinsics and T beside Bouguet's published values;
- dolly: the simulated dolly (3 x 5 views, 12 placements, 0.2 px) calibrated as 15 cameras and rig-constrained,
  scored against the identity constraints and the ground truth; box plots;
- uncertainty: predicted projection uncertainty of the rig-constrained dolly solve against the spread of 20 noisy
  repeats;
- lidar: the targetless edge refinement on the two KITTI object frames, jointly, from 8 fixed 5 cm / 1 degree
  perturbations split equally over the axes and from 6 random-direction ones, beside the baseline (the cost on
  the single 6 % strong-edge threshold, the default before); the edge-offset profile (and its offset from every
  equal-axis start); 8 restarts around the published pose at offsets 0 and the profile's; and how the result
  moves with the range of thresholds averaged over (every range tried, not just the default);
- lidar_synthetic: the same refinement on the synthetic street against exact truth, thin and wide beam, beside
  the single-threshold baseline.

    python benchmarks/bench_calib.py [--data ../shared/data] [--skip-lidar | --lidar-only | --stereo-only]
        -> results/calib.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import RESULTS, environment, write  # noqa: E402

BOUGUET = {
    "left": {"fx": 533.00371, "fy": 533.15260, "cx": 341.58612, "cy": 234.25940},
    "right": {"fx": 536.98262, "fy": 536.56938, "cx": 326.47209, "cy": 249.33257},
    "om": [0.00669, 0.00452, -0.00350],
    "T_mm": [-99.80, 1.12, 0.05],
}


def _median_time(fn, repeats=3):
    times, out = [], None
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return statistics.median(times), min(times), max(times), out


def bench_stereo(folder: Path) -> dict:
    import cv2

    from teleview.calibration.calibrate import calibrate_rig, views_from_detections
    from teleview.calibration.detect import detect_images
    from teleview.calibration.targets import Board
    from teleview.geometry import rvec_from_rotation

    board = Board("chessboard", 9, 6, 0.030)
    images = sorted(folder.glob("left*.jpg")) + sorted(folder.glob("right*.jpg"))

    def ours():
        det = detect_images(images, board)
        views, sizes = views_from_detections(det.detections)
        return det, calibrate_rig(views, sizes, model="pinhole4")

    def opencv():
        pts = {}
        for p in images:
            g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            ok, c = cv2.findChessboardCorners(g, (9, 6))
            if ok:
                pts[p.name] = cv2.cornerSubPix(g, c, (11, 11), (-1, -1), (3, 30, 0.01))
        frames = sorted(n[4:6] for n in pts if n.startswith("left") and f"right{n[4:6]}.jpg" in pts)
        obj = [board.object_points().astype(np.float32)] * len(frames)
        il = [pts[f"left{f}.jpg"] for f in frames]
        ir = [pts[f"right{f}.jpg"] for f in frames]
        _, k1, d1, _, _ = cv2.calibrateCamera(obj, il, (640, 480), None, None, flags=cv2.CALIB_FIX_K3)
        _, k2, d2, _, _ = cv2.calibrateCamera(obj, ir, (640, 480), None, None, flags=cv2.CALIB_FIX_K3)
        out = cv2.stereoCalibrate(
            obj, il, ir, k1, d1, k2, d2, (640, 480), flags=cv2.CALIB_USE_INTRINSIC_GUESS | cv2.CALIB_FIX_K3
        )
        return out

    t_ours, t_ours_min, t_ours_max, (det, cal) = _median_time(ours)
    t_cv, t_cv_min, t_cv_max, cv_out = _median_time(opencv)
    t_det, _, _, _ = _median_time(lambda: detect_images(images, board), repeats=3)
    # the baseline: one detection thread (the earlier code), same images, same run
    t_det_serial, _, _, _ = _median_time(lambda: detect_images(images, board, workers=1), repeats=3)
    rl = cal.camera_from_camera("right", "left")
    t_mm = (rl[:3, 3] * 1000).tolist()
    res = {
        "images": len(images),
        "detected": len(det.detections),
        "skipped": det.skipped,
        "time_s": {
            "ours_detect_and_calibrate_median": t_ours,
            "ours_min": t_ours_min,
            "ours_max": t_ours_max,
            "ours_detect_only": t_det,
            "ours_detect_only_one_thread": t_det_serial,
            "opencv_classic_pipeline_median": t_cv,
            "opencv_min": t_cv_min,
            "ratio_ours_over_opencv": t_ours / t_cv,
        },
        "goal_time_s": 10.0,
        "rms_px": cal.rms_px,
        "outliers_rejected": cal.result.n_outliers,
        "cameras": {},
        "T_mm": t_mm,
        "T_norm_mm": float(np.linalg.norm(t_mm)),
        "T_norm_rel_error_vs_bouguet": float(np.linalg.norm(t_mm) / np.linalg.norm(BOUGUET["T_mm"]) - 1),
        "om": rvec_from_rotation(rl[:3, :3]).tolist(),
        "pose_std_right": cal.pose_std("right").tolist(),
        "bouguet": BOUGUET,
        "opencv_classic": {
            "rms_px": float(cv_out[0]),
            "T_mm": (cv_out[6].ravel() * 1000).tolist(),
            "left_fx": float(cv_out[1][0, 0]),
            "right_fx": float(cv_out[3][0, 0]),
        },
    }
    for name, cam in cal.cameras.items():
        res["cameras"][name] = {
            "fx": cam.fx,
            "fy": cam.fy,
            "cx": cam.cx,
            "cy": cam.cy,
            "dist": cam.dist.tolist(),
            "std": cal.std[name],
            "minus_bouguet": {k: getattr(cam, k) - BOUGUET[name][k] for k in ("fx", "fy", "cx", "cy")},
        }
    return res


def bench_dolly(runs: int) -> dict:
    from teleview.calibration.assessment import (
        GridEstimate,
        assess_grid,
        box_plots,
        estimate_from_calibration,
    )
    from teleview.calibration.calibrate import calibrate_rig
    from teleview.calibration.models import param_names, params_from_camera, project_camera_frame
    from teleview.calibration.simulate import DollyConfig, simulate_dolly
    from teleview.calibration.uncertainty import (
        grid_pixels,
        projection_uncertainty,
        rays_for_pixels,
        worst_direction_std,
    )

    cfg = DollyConfig()
    data = simulate_dolly(cfg)
    truth = GridEstimate(
        "truth",
        param_names("pinhole5"),
        {(c, p): params_from_camera(data.cameras[c], "pinhole5") for c in range(3) for p in range(5)},
        data.world_from_camera,
    )
    out, assessed = {}, []
    for rig, label in ((False, "every view alone"), (True, "rig-constrained")):
        t0 = time.perf_counter()
        cal = calibrate_rig(data.views(rig), data.image_sizes(rig), model="pinhole5")
        el = time.perf_counter() - t0
        a = assess_grid(
            estimate_from_calibration(cal, 3, 5, rig, label),
            3,
            5,
            cfg.camera_spacing_m,
            cfg.dolly_step_m,
            truth,
        )
        assessed.append(a)
        out[label] = {"solve_s": el, **a.summary()}
    free, con = out["every view alone"], out["rig-constrained"]
    out["ratios_free_over_rig"] = {
        "column_distance_mse": free["column_distance_mse_mm2"] / con["column_distance_mse_mm2"],
        "row_distance_mse": free["row_distance_mse_mm2"] / con["row_distance_mse_mm2"],
        "row_rotation_max": free["row_rotation_max_deg"] / con["row_rotation_max_deg"],
    }
    box_plots(assessed, RESULTS / "calib_dolly_boxplots.png")
    # projection uncertainty: predicted (first run) against the spread of `runs` noisy repeats
    pixels, _ = grid_pixels((cfg.width, cfg.height), 80)
    per_cam_proj = {c: [] for c in range(3)}
    preds = {c: [] for c in range(3)}
    for k in range(runs):
        d = simulate_dolly(cfg, seed=k)
        cal = calibrate_rig(d.views(True), d.image_sizes(True), model="pinhole5")
        for c in range(3):
            pts = rays_for_pixels(data.cameras[c], pixels)
            gi = cal.camera_names.index(f"cam{c}")
            p = cal.result.intrinsics[gi]
            per_cam_proj[c].append(project_camera_frame(pts, p, "pinhole5"))
            preds[c].append(
                worst_direction_std(
                    projection_uncertainty(pts, p, cal.result.intrinsic_covariance(gi), "pinhole5")
                )
            )
    ratios = []
    for c in range(3):
        arr = np.array(per_cam_proj[c])
        dd = arr - arr.mean(axis=0)
        emp = worst_direction_std(np.einsum("kni,knj->nij", dd, dd) / (runs - 1))
        ratios.append(np.mean(preds[c], axis=0) / emp)
    r = np.concatenate(ratios)
    out["uncertainty_vs_monte_carlo"] = {
        "runs": runs,
        "ratio_predicted_over_empirical": {
            "median": float(np.median(r)),
            "min": float(r.min()),
            "max": float(r.max()),
        },
        "goal": "within 1/1.5 .. 1.5",
    }
    return out


def _end_error(estimate: np.ndarray, reference: np.ndarray) -> dict:
    """A refinement's end against the reference: per-axis cm, |t| in cm, |r| in degrees."""
    from teleview.calibration.lidar_camera import pose_errors_by_axis

    et, er = pose_errors_by_axis(estimate, reference)
    return {
        "axis_cm": (et * 100).tolist(),
        "cm": float(np.linalg.norm(et) * 100),
        "deg": float(np.linalg.norm(er)),
    }


def bench_lidar(data_dir: Path, trials: int) -> dict:
    import cv2

    from teleview.calibration.lidar_camera import (
        EdgeFrame,
        equal_axis_perturbations,
        image_edge_distances,
        pose_difference,
        pose_errors_by_axis,
        refine_lidar_by_edges,
        refine_lidar_with_restarts,
    )
    from teleview.geometry import as_transform, invert, rotation_from_rvec, transform_points
    from teleview.rig.kitti import kitti_object_rig

    root = data_dir / "kitti" / "object"
    frames, ref = [], None
    for s in ("000000", "000001"):
        rig = kitti_object_rig(root / "calib" / f"{s}.txt")
        t = rig.camera_from_lidar("cam2", "velodyne")
        ref = t if ref is None else ref
        img = cv2.cvtColor(cv2.imread(str(root / "image_2" / f"{s}.png")), cv2.COLOR_BGR2RGB)
        pts = np.fromfile(root / "velodyne" / f"{s}.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
        # the two frames come from drives with different calibrations: express frame 1's scan in a lidar frame
        # consistent with frame 0's extrinsics, so one camera_from_lidar holds for both
        frames.append(EdgeFrame(rig.camera("cam2"), img, transform_points(invert(ref) @ t, pts)))

    def run(perturbations, **refine_kw):
        rows = []
        for p in perturbations:
            pert = p @ ref
            t0 = time.perf_counter()
            est, info = refine_lidar_by_edges(frames, pert, **refine_kw)
            el = time.perf_counter() - t0
            dt, dr = pose_difference(est, ref)
            dt0, dr0 = pose_difference(pert, ref)
            et, er = pose_errors_by_axis(est, ref)
            st, sr = pose_errors_by_axis(pert, ref)
            rows.append(
                {
                    "closer_than_start_on_every_axis": bool(
                        np.all(np.abs(et) < np.abs(st)) and np.all(np.abs(er) < np.abs(sr))
                    ),
                    "start_cm": dt0 * 100,
                    "start_deg": dr0,
                    "end_cm": dt * 100,
                    "end_deg": dr,
                    "end_axis_cm": (et * 100).tolist(),
                    "start_axis_cm": (st * 100).tolist(),
                    "end_axis_deg": er.tolist(),
                    "start_axis_deg": sr.tolist(),
                    "score_start": info["start_score"],
                    "score_end": info["final_score"],
                    "seconds": el,
                }
            )
        ok = [r for r in rows if r["end_cm"] < 2 and r["end_deg"] < 0.3]
        return {
            "trials": rows,
            "goal": "within 2 cm and 0.3 deg, closer than the start on every axis",
            "met_in": f"{len(ok)}/{len(rows)}",
            "rotation_below_0_3_deg_in": f"{sum(r['end_deg'] < 0.3 for r in rows)}/{len(rows)}",
            "translation_below_2_cm_in": f"{sum(r['end_cm'] < 2 for r in rows)}/{len(rows)}",
            "closer_on_every_axis_in": f"{sum(r['closer_than_start_on_every_axis'] for r in rows)}/{len(rows)}",
            "median_end_cm": float(np.median([r["end_cm"] for r in rows])),
            "median_end_deg": float(np.median([r["end_deg"] for r in rows])),
            "median_seconds": float(np.median([r["seconds"] for r in rows])),
        }

    rng = np.random.default_rng(0)
    random_direction = []
    for _ in range(trials):
        d, a = rng.normal(size=3), rng.normal(size=3)
        random_direction.append(
            as_transform(
                rotation_from_rvec(a / np.linalg.norm(a) * np.radians(1.0)), d / np.linalg.norm(d) * 0.05
            )
        )
    from teleview.calibration.lidar_camera import profile_edge_offset

    # the default thresholds' distance maps, once for every refinement below that does not time itself
    stacks = [image_edge_distances(f.image, max_px=24.0) for f in frames]
    start = equal_axis_perturbations(8, seed=7)[0] @ ref
    best, est, _, rows = profile_edge_offset(frames, start, distances=stacks)
    profile_end = _end_error(est, ref)
    # the profile's offset from every equal-axis start: one optimum or several?
    at_best = []
    for p in equal_axis_perturbations(8, seed=7):
        e, info = refine_lidar_by_edges(frames, p @ ref, edge_offset=best, distances=stacks)
        at_best.append({**_end_error(e, ref), "cost": info["cost"]})
    restarts = {}
    for off in (0.0, best):
        e, info = refine_lidar_with_restarts(frames, ref, restarts=8, edge_offset=off, distances=stacks)
        restarts[f"offset {off:g}"] = _restart_summary(e, info, ref)
    single = {}
    for i, name in enumerate(("object/000000", "object/000001")):
        ends = []
        for p in [np.eye(4), *equal_axis_perturbations(8, seed=7)]:
            e, _ = refine_lidar_by_edges(frames[i : i + 1], p @ ref, distances=stacks[i : i + 1])
            ends.append(_end_error(e, ref))
        single[name] = {"from_published": ends[0], "from_equal_axis": ends[1:]}
    # the baseline: the cost on one strong-edge threshold, 6 % (the default before the thresholds were averaged)
    baseline = {
        "edge_fraction": 0.06,
        "equal_axis": run(equal_axis_perturbations(8, seed=7), edge_fraction=0.06),
        "random_direction": run(random_direction, edge_fraction=0.06),
    }
    e, info = refine_lidar_with_restarts(frames, ref, restarts=8, edge_fraction=0.06)
    baseline["restarts_from_published"] = _restart_summary(e, info, ref)
    return {
        "frames": ["object/000000", "object/000001"],
        "single_frame": single,
        "equal_axis": run(equal_axis_perturbations(8, seed=7)),
        "random_direction": run(random_direction),
        "baseline_single_threshold": baseline,
        "threshold_ranges": _threshold_ranges(frames, ref),
        "truth_score": refine_truth_score(frames, ref),
        "edge_offset_profile": {
            "start": "equal_axis[0]",
            "best_offset": best,
            **{f"end_{k}": v for k, v in profile_end.items()},
            "rows": rows,
            "best_offset_from_equal_axis": at_best,
        },
        "restarts_from_published": restarts,
    }


def _restart_summary(kept: np.ndarray, info: dict, ref: np.ndarray) -> dict:
    """refine_lidar_with_restarts' outcome against the reference: the kept end, how many ends were as cheap, their
    spread, and every end's distance from the reference."""
    return {
        **{f"kept_{k}": v for k, v in _end_error(kept, ref).items()},
        "equal_ends": f"{sum(x['equal'] for x in info['ends'])}/{len(info['ends'])}",
        "spread_cm": (info["spread_translation_m"] * 100).tolist(),
        "spread_deg": info["spread_rotation_deg"].tolist(),
        "ends_cm_from_published": [_end_error(x["camera_from_lidar"], ref)["cm"] for x in info["ends"]],
    }


# every range of strong-edge thresholds tried when the averaging was introduced, in the order tried (the default,
# 5-10 % by 1, came first); the figures for all of them are kept, so that the default's margin can be judged
THRESHOLD_RANGES = (
    (0.05, 0.10, 0.01),
    (0.06, 0.12, 0.02),
    (0.04, 0.12, 0.01),
    (0.05, 0.09, 0.01),
    (0.05, 0.10, 0.005),
    (0.04, 0.10, 0.01),
    (0.05, 0.11, 0.01),
    (0.06, 0.10, 0.01),
    (0.04, 0.08, 0.01),
    (0.03, 0.10, 0.01),
    (0.05, 0.10, 0.025),
)


def _threshold_ranges(frames, ref) -> list[dict]:
    """Per range of averaged thresholds: the ends from the 8 equal-axis starts, and the cheapest of 9 ends around
    the published pose (restarts seeded apart from the test starts), i.e. where the cost's minimum lies."""
    from teleview.calibration.lidar_camera import (
        equal_axis_perturbations,
        image_edge_distance,
        pose_errors_by_axis,
        refine_lidar_by_edges,
        refine_lidar_with_restarts,
    )

    maps = {}

    def stack(fractions):
        for f in fractions:
            if f not in maps:
                maps[f] = [image_edge_distance(fr.image, f, 24.0) for fr in frames]
        return [np.stack([maps[f][i] for f in fractions]) for i in range(len(frames))]

    out = []
    for lo, hi, step in THRESHOLD_RANGES:
        fractions = tuple(float(f) for f in np.round(np.arange(lo, hi + 1e-9, step), 4))
        kw = {"edge_fraction": fractions, "distances": stack(fractions)}
        ends = []
        for p in equal_axis_perturbations(8, seed=7):
            e, _ = refine_lidar_by_edges(frames, p @ ref, **kw)
            et, er = pose_errors_by_axis(e, ref)
            st, sr = pose_errors_by_axis(p @ ref, ref)
            ends.append(
                {
                    **_end_error(e, ref),
                    "closer_on_every_axis": bool(
                        np.all(np.abs(et) < np.abs(st)) and np.all(np.abs(er) < np.abs(sr))
                    ),
                }
            )
        kept, info = refine_lidar_with_restarts(frames, ref, restarts=8, seed=11, **kw)
        row = {
            "fractions": fractions,
            "within_2_cm_0_3_deg": f"{sum(x['cm'] < 2 and x['deg'] < 0.3 for x in ends)}/{len(ends)}",
            "closer_on_every_axis": f"{sum(x['closer_on_every_axis'] for x in ends)}/{len(ends)}",
            "end_cm_min": min(x["cm"] for x in ends),
            "end_cm_max": max(x["cm"] for x in ends),
            "end_cm_median": float(np.median([x["cm"] for x in ends])),
            "cheapest_around_published": _restart_summary(kept, info, ref),
        }
        out.append(row)
        print(
            "thresholds",
            lo,
            hi,
            step,
            row["within_2_cm_0_3_deg"],
            round(row["end_cm_min"], 2),
            round(row["end_cm_max"], 2),
        )
    return out


def bench_edge_scene() -> dict:
    """The refinement against exact truth on the synthetic street (teleview.calibration.edge_scene, scenes 0-3):
    per beam (thin, and 1.5 mrad half-width = 0.48 of the 0.18 degree step) and edge offset (0, 0.5, the model's
    0.5 - b / step), the errors from 4 equal-axis starts; and the offset the cost profile picks."""
    from teleview.calibration.edge_scene import KITTI_LIKE_CAMERA_FROM_LIDAR as truth
    from teleview.calibration.edge_scene import edge_scene, render_edge_frame
    from teleview.calibration.lidar_camera import (
        equal_axis_perturbations,
        image_edge_distance,
        image_edge_distances,
        pose_errors_by_axis,
        profile_edge_offset,
        refine_lidar_by_edges,
    )

    out = {}
    for name, b in (("thin", 0.0), ("wide_1.5mrad", 1.5e-3)):
        frames = [render_edge_frame(edge_scene(s), seed=100 + s, beam_halfwidth_rad=b) for s in range(4)]
        stacks = [image_edge_distances(f.image, max_px=24.0) for f in frames]
        single = [image_edge_distance(f.image, 0.06, 24.0) for f in frames]
        model = 0.5 - b / np.radians(0.18)
        cases = {}
        for label, off in (("0", 0.0), ("0.5", 0.5), ("model", model)):
            ends = []
            for p in equal_axis_perturbations(4, seed=7):
                est, _ = refine_lidar_by_edges(frames, p @ truth, edge_offset=off, distances=stacks)
                ends.append(_end_error(est, truth))
            cases[label] = {
                "offset": off,
                "max_cm": max(e["cm"] for e in ends),
                "max_deg": max(e["deg"] for e in ends),
                "ends": ends,
            }
        # the baseline: one strong-edge threshold, 6 %
        cases["baseline_single_threshold"] = {}
        for label, off in (("0", 0.0), ("0.5", 0.5)):
            ends = [
                _end_error(
                    refine_lidar_by_edges(frames, p @ truth, edge_offset=off, distances=single)[0], truth
                )
                for p in equal_axis_perturbations(4, seed=7)
            ]
            cases["baseline_single_threshold"][label] = {
                "offset": off,
                "max_cm": max(e["cm"] for e in ends),
                "ends": ends,
            }
        best, est, _, rows = profile_edge_offset(
            frames, equal_axis_perturbations(1, seed=7)[0] @ truth, distances=stacks
        )
        et, _ = pose_errors_by_axis(est, truth)
        cases["profile"] = {
            "model_offset": model,
            "best_offset": best,
            "end_cm": float(np.linalg.norm(et) * 100),
            "rows": rows,
        }
        if b == 0.0:
            # independent captures of the same scenes (lidar phase and both sensors' noise drawn anew)
            caps = []
            for c in range(8):
                again = [render_edge_frame(edge_scene(s), seed=1000 * c + s) for s in range(4)]
                est, _ = refine_lidar_by_edges(
                    again, equal_axis_perturbations(1, seed=7)[0] @ truth, edge_offset=0.5
                )
                et, er = pose_errors_by_axis(est, truth)
                caps.append(np.concatenate([et * 100, er]))
            caps = np.array(caps)
            cases["captures_offset_0.5"] = {
                "n": len(caps),
                "mean_axis_cm": caps[:, :3].mean(0).tolist(),
                "std_axis_cm": caps[:, :3].std(0, ddof=1).tolist(),
                "std_axis_deg": caps[:, 3:].std(0, ddof=1).tolist(),
                "max_cm": float(np.linalg.norm(caps[:, :3], axis=1).max()),
            }
        out[name] = cases
        print(
            name,
            {k: round(v.get("max_cm", v.get("end_cm", 0.0)), 2) for k, v in cases.items()},
            "profile",
            best,
        )
    return out


def plot_kitti_ends(lidar: dict, path: Path) -> Path:
    """Where the refinement ends on KITTI, from calib.json's ``lidar`` payload: lateral against forward error of
    every start (equal-axis and random), on the default thresholds and on the single 6 % one, with the issue's
    2 cm circle around the published extrinsics."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 2, figsize=(10, 4.6), sharex=True, sharey=True)
    sets = (
        ("averaged over 5-10 % (default)", lidar),
        ("6 % alone (baseline)", lidar["baseline_single_threshold"]),
    )
    for ax, (title, block) in zip(axes, sets, strict=True):
        for key, marker, label in (
            ("equal_axis", "o", "8 equal-axis starts"),
            ("random_direction", "^", "6 random"),
        ):
            trials = block[key]["trials"]
            ends = np.array([t["end_axis_cm"] for t in trials])
            starts = np.array([t["start_axis_cm"] for t in trials])
            ax.scatter(starts[:, 0], starts[:, 2], marker=marker, facecolors="none", edgecolors="0.6", s=30)
            ax.scatter(
                ends[:, 0],
                ends[:, 2],
                marker=marker,
                s=36,
                label=f"{label}: {block[key]['met_in']} within 2 cm",
            )
        ax.add_patch(plt.Circle((0, 0), 2.0, fill=False, ls="--", color="tab:red"))
        ax.plot(0, 0, "k+", ms=12)
        ax.set_title(title)
        ax.set_xlabel("lateral error x (cm, camera frame)")
        ax.set_aspect("equal")
        ax.grid(alpha=0.3)
        ax.legend(loc="lower left", fontsize=8)
    axes[0].set_ylabel("forward error z (cm)")
    axes[0].set_xlim(-3.5, 3.5)
    axes[0].set_ylim(-3.5, 3.5)
    fig.suptitle(
        "KITTI targetless refinement: ends (filled) from 5 cm / 1 deg starts (grey, some beyond the axes)\n"
        "dashed: 2 cm in x-z; the goal is on the 3-D error, and the vertical y adds 0.5-0.9 cm"
    )
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def refine_truth_score(frames, ref) -> float:
    """Edge-alignment score (1.5 px closeness map) at the published extrinsics, for comparison with the ends."""
    from teleview.calibration.lidar_camera import (
        edge_alignment_score,
        image_edge_distances,
        lidar_depth_edges,
    )

    fields = [np.exp(-image_edge_distances(f.image) / 1.5).mean(0).astype(np.float32) for f in frames]
    return edge_alignment_score(ref, frames, fields, [lidar_depth_edges(f.points_in_lidar) for f in frames])


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--data", type=Path, default=Path(__file__).resolve().parent.parent.parent / "shared" / "data"
    )
    ap.add_argument("--runs", type=int, default=20)
    ap.add_argument("--lidar-trials", type=int, default=6)
    ap.add_argument("--skip-lidar", action="store_true")
    ap.add_argument(
        "--stereo-only", action="store_true", help="rerun the stereo timing only (kept beside the rest)"
    )
    ap.add_argument(
        "--lidar-only", action="store_true", help="rerun the lidar part only (kept beside the rest)"
    )
    args = ap.parse_args()
    if args.stereo_only or args.lidar_only:
        import json

        path = RESULTS / "calib.json"
        payload = json.loads(path.read_text()) if path.exists() else {}
        env = environment(("numpy", "scipy", "opencv-contrib-python-headless"))
        if args.stereo_only:
            payload["stereo"] = bench_stereo(args.data / "calib" / "opencv_stereo")
            payload["stereo"]["environment"] = env
            print("stereo", payload["stereo"]["time_s"])
        if args.lidar_only:
            payload["lidar"] = bench_lidar(args.data, args.lidar_trials)
            payload["lidar"]["environment"] = env
            plot_kitti_ends(payload["lidar"], RESULTS / "calib_kitti_ends.png")
            payload["lidar_synthetic"] = bench_edge_scene()
            print(
                "lidar",
                {
                    k: v["met_in"]
                    for k, v in payload["lidar"].items()
                    if isinstance(v, dict) and "met_in" in v
                },
            )
        print("wrote", write("calib", payload))
        return
    payload = {"environment": environment(("numpy", "scipy", "opencv-contrib-python-headless"))}
    payload["stereo"] = bench_stereo(args.data / "calib" / "opencv_stereo")
    print("stereo", payload["stereo"]["time_s"], payload["stereo"]["rms_px"], payload["stereo"]["T_mm"])
    payload["dolly"] = bench_dolly(args.runs)
    print("dolly", payload["dolly"]["ratios_free_over_rig"], payload["dolly"]["uncertainty_vs_monte_carlo"])
    if not args.skip_lidar:
        payload["lidar"] = bench_lidar(args.data, args.lidar_trials)
        plot_kitti_ends(payload["lidar"], RESULTS / "calib_kitti_ends.png")
        payload["lidar_synthetic"] = bench_edge_scene()
        print(
            "lidar", payload["lidar"]["equal_axis"]["met_in"], payload["lidar"]["random_direction"]["met_in"]
        )
    print("wrote", write("calib", payload))


if __name__ == "__main__":
    main()
