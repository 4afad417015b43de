"""The view-generation measurements, as functions that return plain dicts (``teleview eval views``,
``benchmarks/bench_pipeline.py``).

- depth completion, guided vs IP-Basic, side by side: the Middlebury motorcycle (scikit-image; sparse input every
  6th row and 2nd column of the ground truth; RMSE and share of pixels off by more than 1 px, in disparity, on the
  valid pixels not sampled) and the KITTI object frames (10 % of the projected lidar points held out, seed 0;
  RMSE and MAE in metres at the held-out points);
- temporal filter on the sim: oscillation amplitude on a motionless sequence, missing share, error on moving rays;
- occluder removal and novel views on the sim against its exact renders; the motorcycle warped left to right;
- the pipeline's speed at 1280x720 with two cameras and a 64x1024 lidar, with the IP-Basic pipeline as baseline.

Needs scikit-image (a dev dependency) for the Middlebury pair and SSIM, and the simulator.
"""

from __future__ import annotations

import os
import platform
import subprocess
import time
from pathlib import Path

import numpy as np

from teleview.depth import TemporalFilter, complete, oscillation_amplitude, range_image
from teleview.geometry import CameraModel, as_transform
from teleview.rig import CameraSpec, Rig
from teleview.views.novel import render
from teleview.views.pipeline import PipelineConfig, ViewPipeline
from teleview.views.report import StageReport

__all__ = [
    "completion_middlebury",
    "completion_kitti",
    "filter_sim",
    "views_sim",
    "warp_motorcycle",
    "pipeline_speed",
    "machine_info",
    "run_all",
    "format_table",
]

MB_F_PX, MB_BASELINE_M, MB_DOFFS_PX, MB_CX, MB_CY = 994.978, 0.193001, 31.086, 311.193, 254.877
THESIS_TOTAL_MS, THESIS_DEPTH_MS = 50.0, 37.0


def _psnr(a, b, mask) -> float:
    err = (a.astype(np.float64) - b.astype(np.float64))[mask]
    return float(10 * np.log10(255.0**2 / max(float(np.mean(err**2)), 1e-12)))


def _ssim(a, b, mask) -> float:
    from skimage.metrics import structural_similarity

    _, smap = structural_similarity(a, b, channel_axis=2, full=True, data_range=255)
    return float(smap.mean(axis=2)[mask].mean())


def _timed(fn, repeat: int = 5):
    fn()
    times = []
    out = None
    for _ in range(repeat):
        t0 = time.perf_counter()
        out = fn()
        times.append((time.perf_counter() - t0) * 1e3)
    return out, float(np.median(times))


def _timed_side_by_side(fns: dict, repeat: int = 21) -> tuple[dict, dict]:
    """Median ms of each function, the repeats interleaved (A B A B ...) so a change in machine load hits all."""
    outs = {k: f() for k, f in fns.items()}
    times: dict = {k: [] for k in fns}
    for _ in range(repeat):
        for k, f in fns.items():
            t0 = time.perf_counter()
            outs[k] = f()
            times[k].append((time.perf_counter() - t0) * 1e3)
    return outs, {k: float(np.median(v)) for k, v in times.items()}


def _motorcycle():
    import skimage.data

    left, right, disp = skimage.data.stereo_motorcycle()
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.zeros(disp.shape, np.float32)
    depth[valid] = MB_F_PX * MB_BASELINE_M / (disp[valid] + MB_DOFFS_PX)
    return left, right, disp, valid, depth


def completion_middlebury(repeat: int = 21) -> dict:
    left, _, disp, valid, depth = _motorcycle()
    sampled = np.zeros_like(valid)
    sampled[::6, ::2] = True
    sparse = np.where(sampled & valid, depth, 0).astype(np.float32)
    ev = valid & ~sampled
    out = {}
    dense_by, ms_by = _timed_side_by_side(
        {m: (lambda m=m: complete(sparse, left, method=m)) for m in ("ipbasic", "guided")}, repeat
    )
    for method in ("ipbasic", "guided"):
        dense, ms = dense_by[method], ms_by[method]
        d = np.where(dense > 0, MB_F_PX * MB_BASELINE_M / np.maximum(dense, 1e-6) - MB_DOFFS_PX, 0)
        err = d[ev] - disp[ev]
        out[method] = {
            "rmse_px": float(np.sqrt(np.mean(err**2))),
            "bad1_share": float(np.mean(np.abs(err) > 1)),
            "ms": ms,
        }
    return out


def _kitti_frame(root: Path, fid: str):
    import cv2

    cal = {}
    for line in (root / "calib" / f"{fid}.txt").read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            cal[k] = np.array(v.split(), float)
    p2 = cal["P2"].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = cal["R0_rect"].reshape(3, 3)
    tr = np.eye(4)
    tr[:3] = cal["Tr_velo_to_cam"].reshape(3, 4)
    img = cv2.cvtColor(cv2.imread(str(root / "image_2" / f"{fid}.png")), cv2.COLOR_BGR2RGB)
    pts = np.fromfile(root / "velodyne" / f"{fid}.bin", np.float32).reshape(-1, 4)[:, :3]
    x = np.c_[pts, np.ones(len(pts))] @ (p2 @ r0 @ tr).T
    ok = x[:, 2] > 0.5
    z = x[ok, 2]
    u, v = np.rint(x[ok, 0] / z).astype(int), np.rint(x[ok, 1] / z).astype(int)
    h, w = img.shape[:2]
    inb = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    order = np.argsort(-z[inb])
    depth = np.zeros((h, w), np.float32)
    depth[v[inb][order], u[inb][order]] = z[inb][order]
    return img, depth


def completion_kitti(data_dir: Path, repeat: int = 21) -> dict:
    root = Path(data_dir) / "kitti" / "object"
    out = {}
    for fid in ("000000", "000001"):
        img, depth = _kitti_frame(root, fid)
        vv, uu = np.nonzero(depth)
        hold = np.random.default_rng(0).random(vv.size) < 0.10
        sparse = depth.copy()
        sparse[vv[hold], uu[hold]] = 0
        truth = depth[vv[hold], uu[hold]]
        out[fid] = {}
        dense_by, ms_by = _timed_side_by_side(
            {m: (lambda m=m, s=sparse, i=img: complete(s, i, method=m)) for m in ("ipbasic", "guided")},
            repeat,
        )
        for method in ("ipbasic", "guided"):
            dense, ms = dense_by[method], ms_by[method]
            err = dense[vv[hold], uu[hold]] - truth
            out[fid][method] = {
                "rmse_m": float(np.sqrt(np.mean(err**2))),
                "mae_m": float(np.mean(np.abs(err))),
                "ms": ms,
                "held_out": int(hold.sum()),
            }
    return out


def filter_sim(scans: int = 40, warm_up_scans: int = 10, columns: int = 1024) -> dict:
    """Thesis metric on the sim's motionless sequence (after ``warm_up_scans``, and over all scans) and the error
    on moving rays (true range changed by more than 5 cm since the last scan) with movers present."""
    from teleview.sim import MineDrift, SimConfig

    out: dict = {"scans": scans, "warm_up_scans": warm_up_scans}
    for label, cfg in (
        ("motionless", SimConfig(seed=0, movers=(), boom=None)),
        ("moving", SimConfig(seed=0, boom=None)),
    ):
        drift = MineDrift(cfg.with_lidar(columns=columns).with_camera_size(160, 90))
        lid = drift.rig.lidars["lidar"]
        f = TemporalFilter.for_lidar(lid)
        raw, fil, tru, ms = [], [], [], []
        for k in range(scans):
            s = drift.lidar_scan(k)
            t0 = time.perf_counter()
            o = f.update(s)
            ms.append((time.perf_counter() - t0) * 1e3)
            raw.append(range_image(s, lid.beams, lid.columns))
            fil.append(range_image(o.scan, lid.beams, lid.columns))
            tru.append(range_image(drift.lidar_truth(k), lid.beams, lid.columns))
        raw, fil, tru = np.array(raw), np.array(fil), np.array(tru)
        if label == "motionless":
            for part, sl in (("after_warm_up", slice(warm_up_scans, None)), ("all_scans", slice(None))):
                for inc in (False, True):
                    key = "including_missing" if inc else "excluding_missing"
                    a, b = oscillation_amplitude(raw[sl], inc), oscillation_amplitude(fil[sl], inc)
                    out.setdefault(part, {})[key] = {
                        "unfiltered": a,
                        "filtered": b,
                        "amplitude_reduction": 1 - b["average"] / a["average"],
                        "median_reduction": 1 - b["median"] / a["median"],
                        "missing_reduction": 1 - b["missing_share"] / a["missing_share"],
                    }
            out["filter_ms_per_scan"] = float(np.median(ms))
        else:
            moving = np.zeros(tru.shape, bool)
            moving[1:] = np.abs(tru[1:] - tru[:-1]) > 0.05
            moving[:warm_up_scans] = False
            sel = moving & np.isfinite(raw) & np.isfinite(fil) & np.isfinite(tru)
            er, ef = np.abs(raw - tru)[sel], np.abs(fil - tru)[sel]
            out["moving_rays"] = {
                "samples": int(sel.sum()),
                "unfiltered_mae_m": float(er.mean()),
                "filtered_mae_m": float(ef.mean()),
                "unfiltered_p95_m": float(np.percentile(er, 95)),
                "filtered_p95_m": float(np.percentile(ef, 95)),
            }
    return out


def _seen_by(drift, cam_v: CameraModel, depth_v: np.ndarray, names_times: dict) -> np.ndarray:
    v, u = np.nonzero(depth_v > 0)
    pts = cam_v.unproject(np.column_stack([u, v]).astype(float), depth_v[v, u])
    seen = np.zeros(depth_v.shape, bool)
    for name, t in names_times.items():
        c = drift.rig.camera(name)
        gt = drift.ground_truth(name, t)
        uv, z = c.project(pts)
        ok = c.in_image(uv) & (z > 0)
        uv = np.nan_to_num(uv, nan=-1.0, posinf=-1.0, neginf=-1.0)
        uu = np.clip(np.rint(uv[:, 0]), 0, c.width - 1).astype(int)
        vv = np.clip(np.rint(uv[:, 1]), 0, c.height - 1).astype(int)
        ok &= (gt.depth_without_occluder[vv, uu] >= z * 0.98) & ~gt.occluder_mask[vv, uu]
        seen[v[ok], u[ok]] = True
    return seen


def views_sim(width: int = 1280, height: int = 720, frames: int = 8) -> dict:
    """Occluder removal (where B sees the region) and both default novel views against the sim's exact renders."""
    from teleview.sim import MineDrift, SimConfig

    drift = MineDrift(SimConfig(seed=0).with_camera_size(width, height))
    pipe = ViewPipeline(drift.rig, PipelineConfig())
    res = fr = None
    for seq in range(frames):
        fr = {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}
        res = pipe.process(fr, drift.lidar_scan(seq * 10 // 25) if seq % 2 == 0 else None)
    ta, tb = fr["cam_a"].capture_ns, fr["cam_b"].capture_ns
    ga = drift.ground_truth("cam_a", ta)
    # occluder pixels of A whose true surface (behind the boom) camera B sees
    seen = (
        _seen_by(drift, drift.rig.camera("cam_a"), ga.depth_without_occluder, {"cam_b": tb})
        & ga.occluder_mask
    )
    out = {
        "size": [width, height],
        "occluder": {
            "pixels": int(ga.occluder_mask.sum()),
            "seen_by_b_share": float(seen.sum() / max(1, ga.occluder_mask.sum())),
            "psnr_db_where_b_sees": _psnr(res.augmented, ga.image_without_occluder, seen),
            "ssim_where_b_sees": _ssim(res.augmented, ga.image_without_occluder, seen),
            "psnr_db_whole_region": _psnr(res.augmented, ga.image_without_occluder, ga.occluder_mask),
            "psnr_db_unremoved": _psnr(fr["cam_a"].image, ga.image_without_occluder, seen),
            "mask_iou": float(
                (res.occluder_mask & ga.occluder_mask).sum() / (res.occluder_mask | ga.occluder_mask).sum()
            ),
        },
        "novel": {},
        "flags": res.flags,
    }
    for name, cam in pipe.novel_cameras.items():
        img, depth = drift.render(cam, ta, with_occluder=False)
        seen_v = _seen_by(drift, cam, depth, {"cam_a": ta, "cam_b": tb})
        out["novel"][name] = {
            "size": [cam.width, cam.height],
            "psnr_db_seen": _psnr(res.novel[name], img, seen_v),
            "seen_share": float(seen_v.mean()),
            "psnr_db_all": _psnr(res.novel[name], img, np.ones(seen_v.shape, bool)),
        }
    return out


def warp_motorcycle() -> dict:
    left, right, _, _, depth = _motorcycle()
    h, w = depth.shape
    dense = complete(depth, left)
    cam_l = CameraModel("left", w, h, [[MB_F_PX, 0, MB_CX], [0, MB_F_PX, MB_CY], [0, 0, 1]])
    cam_r = CameraModel(
        "right",
        w,
        h,
        [[MB_F_PX, 0, MB_CX + MB_DOFFS_PX], [0, MB_F_PX, MB_CY], [0, 0, 1]],
        world_from_camera=as_transform(None, [MB_BASELINE_M, 0, 0]),
    )
    rig = Rig("middlebury", {"left": CameraSpec(cam_l)})
    res, ms = _timed(lambda: render(rig, {"left": left}, {"left": dense}, cam_r), 3)
    everything = np.ones((h, w), bool)
    return {
        "psnr_db_covered": _psnr(res.image, right, res.covered),
        "covered_share": float(res.covered.mean()),
        "psnr_db_all_holes_filled": _psnr(res.image, right, everything),
        "psnr_db_unwarped_left": _psnr(left, right, everything),
        "render_ms": ms,
    }


def sim_stream(drift, frames: int, progress=None) -> list:
    """The first ``frames`` camera frames of ``drift`` (25 fps) as a live pipeline gets them: per frame
    ``({camera: Frame}, Scan or None)``, a scan delivered with the first frame after it is complete (10 Hz).
    ``progress(iterable)`` may wrap the frame range (a progress bar)."""
    out = []
    next_scan = 0
    seqs = range(frames) if progress is None else progress(range(frames))
    for seq in seqs:
        fr = {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}
        scan = None
        t = max(f.capture_ns for f in fr.values())
        while drift.scan_time_ns(next_scan + 1) <= t:
            next_scan += 1
            scan = drift.lidar_scan(next_scan - 1)
        out.append((fr, scan))
    return out


def pipeline_speed(
    width: int = 1280, height: int = 720, frames: int = 50, methods=("guided", "ipbasic"), progress=None
) -> dict:
    """Per-frame stage times (ms) over ``frames`` camera frames at 25 fps with 10 Hz scans, per completion method.

    Frames and scans are rendered before timing; each method gets a fresh pipeline (construction = warm-up,
    timed separately). The first frame's total is reported to show that no JIT happens inside the stream.
    """
    from teleview.sim import MineDrift, SimConfig

    drift = MineDrift(SimConfig(seed=0).with_camera_size(width, height))
    inputs = sim_stream(drift, frames)
    from teleview.views.allocator import tune_allocator

    out: dict = {
        "size": [width, height],
        "frames": frames,
        "lidar": [64, 1024],
        "malloc_tuned": tune_allocator(),
    }
    variants = [(m, PipelineConfig(completion=m)) for m in methods]
    if "guided" in methods:
        # the baselines: completion and novel views in one thread; depth completed and splatted for every frame
        variants.append(("guided_1_thread", PipelineConfig(completion="guided", threads=1)))
        variants.append(("guided_depth_per_frame", PipelineConfig(completion="guided", depth_per_frame=True)))
    scan_frame = np.array([scan is not None for _, scan in inputs])
    for method, config in variants:
        t0 = time.perf_counter()
        pipe = ViewPipeline(drift.rig, config)
        warm = time.perf_counter() - t0
        every, with_scan, between = StageReport(), StageReport(), StageReport()
        for fr, scan in inputs:
            res = pipe.process(fr, scan)
            every.add_result(res)
            # frames that brought a new scan (filter, projection, pierce, ground, completion run) and the others
            (with_scan if scan is not None else between).add_result(res)
            if progress is not None:
                progress()
        out[method] = {
            "construct_and_warm_up_s": warm,
            "first_frame_ms": float(every.times("total")[0]),
            "median_ms": every.median_ms(),
            "p90_ms": every.percentile_ms(90),
            "mean_ms": every.mean_ms(),
            "scan_frames": int(scan_frame.sum()),
            "scan_frame_median_ms": with_scan.median_ms(),
            "between_scans_median_ms": between.median_ms(),
            "mean_fps": float(1000.0 / every.mean_ms()["total"]),
        }
    if "guided" in out and "ipbasic" in out:
        out["total_ratio_guided_over_ipbasic"] = (
            out["guided"]["median_ms"]["total"] / out["ipbasic"]["median_ms"]["total"]
        )
    out["loadavg_after"] = list(os.getloadavg())
    out["thesis_ms"] = {"total": THESIS_TOTAL_MS, "depth": THESIS_DEPTH_MS}
    out["targets_ms"] = {"total": 25.0, "depth": 12.0}
    return out


def machine_info() -> dict:
    import cv2
    import numba

    try:
        commit = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            capture_output=True,
            text=True,
            cwd=Path(__file__).parent,
            check=False,
        ).stdout.strip()
    except OSError:
        commit = ""
    return {
        "commit": commit,
        "platform": platform.platform(),
        "processor": platform.processor(),
        "cpu_count": os.cpu_count(),
        "python": platform.python_version(),
        "numpy": np.__version__,
        "numba": numba.__version__,
        "opencv": cv2.__version__,
        "loadavg": list(os.getloadavg()),
    }


def run_all(data_dir: Path | None = None, quick: bool = False, progress=None) -> dict:
    """Every measurement; ``quick`` uses a smaller sim and fewer frames (for a smoke run)."""
    from teleview.views.allocator import tune_allocator

    out = {"machine": machine_info()}
    out["machine"]["malloc_tuned"] = tune_allocator()
    out["completion_middlebury"] = completion_middlebury()
    if data_dir is not None and (Path(data_dir) / "kitti" / "object").exists():
        out["completion_kitti"] = completion_kitti(data_dir)
    out["filter_sim"] = filter_sim(scans=20 if quick else 40, columns=256 if quick else 1024)
    out["views_sim"] = views_sim(*((320, 180) if quick else (1280, 720)))
    out["warp_motorcycle"] = warp_motorcycle()
    out["pipeline_speed"] = pipeline_speed(*((320, 180, 10) if quick else (1280, 720, 50)), progress=progress)
    out["machine"]["loadavg_after"] = list(os.getloadavg())
    return out


def format_table(r: dict) -> str:
    """A plain-text summary of :func:`run_all`'s result."""
    lines = []
    m = r["completion_middlebury"]
    lines.append("depth completion, Middlebury motorcycle (disparity px):   RMSE    >1px    ms")
    for k in ("ipbasic", "guided"):
        lines.append(f"  {k:<10} {m[k]['rmse_px']:>44.3f} {m[k]['bad1_share']:>7.1%} {m[k]['ms']:>6.1f}")
    if "completion_kitti" in r:
        lines.append("depth completion, KITTI held-out lidar points (m):       RMSE     MAE    ms")
        for fid, v in r["completion_kitti"].items():
            for k in ("ipbasic", "guided"):
                lines.append(
                    f"  {fid} {k:<10} {v[k]['rmse_m']:>37.3f} {v[k]['mae_m']:>7.3f} {v[k]['ms']:>6.1f}"
                )
    f = r["filter_sim"]
    for part in ("after_warm_up", "all_scans"):
        for key in ("excluding_missing", "including_missing"):
            e = f[part][key]
            lines.append(
                f"filter ({part}, {key}): amplitude avg {e['unfiltered']['average']:.4f} -> "
                f"{e['filtered']['average']:.4f} m ({e['amplitude_reduction']:.0%}), median "
                f"{e['unfiltered']['median']:.4f} -> {e['filtered']['median']:.4f}, missing "
                f"{e['unfiltered']['missing_share']:.2%} -> {e['filtered']['missing_share']:.2%}"
            )
    mv = f["moving_rays"]
    lines.append(
        f"filter on moving rays: MAE {mv['unfiltered_mae_m']:.4f} -> {mv['filtered_mae_m']:.4f} m, "
        f"p95 {mv['unfiltered_p95_m']:.4f} -> {mv['filtered_p95_m']:.4f} m  (thesis: 0.076 -> 0.039 m)"
    )
    o = r["views_sim"]["occluder"]
    lines.append(
        f"occluder removal: {o['psnr_db_where_b_sees']:.1f} dB, SSIM {o['ssim_where_b_sees']:.3f} where B sees "
        f"({o['seen_by_b_share']:.0%} of the region); whole region {o['psnr_db_whole_region']:.1f} dB; "
        f"boom left in {o['psnr_db_unremoved']:.1f} dB"
    )
    for name, v in r["views_sim"]["novel"].items():
        lines.append(f"novel view {name!r}: {v['psnr_db_seen']:.1f} dB over the {v['seen_share']:.0%} seen")
    w = r["warp_motorcycle"]
    lines.append(
        f"motorcycle left->right: {w['psnr_db_covered']:.1f} dB covered ({w['covered_share']:.0%}), "
        f"{w['psnr_db_all_holes_filled']:.1f} dB all (unwarped {w['psnr_db_unwarped_left']:.1f} dB)"
    )
    s = r["pipeline_speed"]
    for k in ("guided", "ipbasic", "guided_1_thread", "guided_depth_per_frame"):
        if k in s:
            md = s[k]["median_ms"]
            line = (
                f"pipeline {s['size'][0]}x{s['size'][1]} ({k}): median total {md['total']:.1f} ms, depth "
                f"{md['depth']:.1f} ms (thesis 50 / 37 ms; target 25 / 12 ms); first frame "
                f"{s[k]['first_frame_ms']:.1f} ms; " + ", ".join(f"{st} {md[st]:.1f}" for st in md)
            )
            if "scan_frame_median_ms" in s[k]:
                sm = s[k]["scan_frame_median_ms"]
                line += (
                    f"\n  frames with a new scan ({s[k]['scan_frames']}): median total {sm['total']:.1f} ms, depth "
                    f"stages {sm['depth']:.1f} ms; between scans {s[k]['between_scans_median_ms']['total']:.1f} ms; "
                    f"mean {s[k]['mean_ms']['total']:.1f} ms ({s[k]['mean_fps']:.1f} fps)"
                )
            lines.append(line)
    lines.append(f"machine: {r['machine']['cpu_count']} CPUs, load {r['machine']['loadavg']}")
    return "\n".join(lines)
