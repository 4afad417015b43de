"""Depth completion measured on real lidar, Middlebury and the sim, with the baselines in the same run.

Every case is a sparse depth image with ground truth it did not see:

- real lidar (KITTI): 10 % of the projected lidar points are held out (fixed seed); the error is measured at
  those pixels. Sources: the two KITTI object frames (colour image, Velodyne HDL-64E, their calibration), the
  KITTI raw lidar sequence projected into the rectified left colour camera through the 2011-09-26 raw
  calibration (no image: colour-free completion), and a 32-beam version of each, made by keeping every other
  beam ring.
- Middlebury 2014 motorcycle (scikit-image): samples on every 6th row and 2nd column of the ground-truth
  disparity, error in disparity pixels on the valid pixels not sampled.
- the sim (1280x720 by default): one lidar scan projected into camera A, error on every pixel of the exact
  depth render (its share off by more than 10 %) and on held-out points.

Methods: teleview's completions (:data:`teleview.depth.METHODS`) and the baselines ``linear`` and ``nearest``
(scipy ``griddata`` on the sparse samples, in pixel coordinates). Each case names whether it is used to tune the
completion (``role = "tuning"``) or is held out for validation (``"validation"``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.depth.completion import complete
from teleview.rig.kitti import read_kitti_object_calib, read_kitti_raw_calib

__all__ = [
    "DepthCase",
    "BASELINES",
    "hdl64_rings",
    "keep_every_other_ring",
    "hold_out",
    "project_points",
    "kitti_object_case",
    "kitti_sequence_case",
    "middlebury_case",
    "sim_case",
    "real_cases",
    "run_method",
    "measure",
    "evaluate",
    "format_report",
]

#: baselines measured beside teleview's methods (scipy griddata in pixel coordinates)
BASELINES = ("linear", "nearest")
HOLD_OUT_SHARE = 0.10
SEED = 0
#: the cases the completion's parameters were chosen on; every other case is validation
TUNING_CASES = ("kitti-object-000000-64", "kitti-sequence-000000-64")

MB_F_PX, MB_BASELINE_M, MB_DOFFS_PX = 994.978, 0.193001, 31.086  # Middlebury motorcycle, quarter size


@dataclass(frozen=True, eq=False)
class DepthCase:
    """One measurement: the ``sparse`` input (H, W) float32 metres (0 = unknown), the ``image`` (H, W, 3) uint8
    RGB or None (colour-free), and the truth: ``truth_m`` at pixels (``rows``, ``cols``)."""

    name: str
    source: str  # "kitti-object", "kitti-sequence", "middlebury", "sim"
    beams: int | None
    role: str  # "tuning" or "validation"
    sparse: np.ndarray
    image: np.ndarray | None
    rows: np.ndarray
    cols: np.ndarray
    truth_m: np.ndarray
    unit: str = "mm"  # how errors are reported: "mm" (depth) or "px" (Middlebury disparity)
    extra: dict = field(default_factory=dict)


# -- lidar helpers ----------------------------------------------------------------------------------------------
def hdl64_rings(points_in_lidar: np.ndarray) -> np.ndarray:
    """Beam ring index (0 = top) of each point of a Velodyne HDL-64E scan, (N,) int16.

    A KITTI scan lists its points laser by laser, each laser sweeping once around: a new ring starts where the
    azimuth jumps back by more than half a turn (jumps fewer than 256 points after the last are noise). Where
    that does not give 64 rings (a scan not in sensor order) the rings come from the elevation angle: its 64
    quantiles.
    """
    p = np.asarray(points_in_lidar, np.float64)
    n = p.shape[0]
    az = np.arctan2(p[:, 1], p[:, 0])
    jumps = np.flatnonzero(np.diff(az) < -np.pi) + 1
    starts: list[int] = []
    last = 0
    for j in jumps:
        if j - last >= 256:
            starts.append(int(j))
            last = int(j)
    if len(starts) == 63:
        return (np.searchsorted(np.asarray(starts), np.arange(n), side="right")).astype(np.int16)
    elev = np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1]))
    edges = np.quantile(elev, np.linspace(0, 1, 65)[1:-1])
    return (63 - np.searchsorted(edges, elev)).astype(np.int16)


def keep_every_other_ring(points_in_lidar: np.ndarray) -> np.ndarray:
    """The points of the even rings of an HDL-64E scan: a 32-beam scan of the same scene."""
    p = np.asarray(points_in_lidar)
    return p[hdl64_rings(p) % 2 == 0]


def project_points(points: np.ndarray, image_from_lidar: np.ndarray, width: int, height: int) -> np.ndarray:
    """(H, W) float32 depth along the camera z of (N, 3) lidar points through a 3x4 projection; nearest wins."""
    p = np.asarray(points, np.float64)
    x = np.c_[p, np.ones(len(p))] @ np.asarray(image_from_lidar, np.float64).T
    ok = x[:, 2] > 0.5
    z = x[ok, 2]
    u = np.rint(x[ok, 0] / z).astype(np.int64)
    v = np.rint(x[ok, 1] / z).astype(np.int64)
    inb = (u >= 0) & (u < width) & (v >= 0) & (v < height)
    u, v, z = u[inb], v[inb], z[inb]
    order = np.argsort(-z, kind="stable")
    depth = np.zeros((height, width), np.float32)
    depth[v[order], u[order]] = z[order]  # nearest point written last
    return depth


def hold_out(depth: np.ndarray, share: float = HOLD_OUT_SHARE, seed: int = SEED):
    """``(sparse, rows, cols, truth)``: ``share`` of the depth's pixels with a value, chosen with ``seed``,
    removed from ``sparse`` and returned as the truth."""
    vv, uu = np.nonzero(depth > 0)
    hold = np.random.default_rng(seed).random(vv.size) < share
    sparse = depth.copy()
    sparse[vv[hold], uu[hold]] = 0
    return sparse, vv[hold], uu[hold], depth[vv[hold], uu[hold]].astype(np.float64)


def _read_velodyne(path: Path) -> np.ndarray:
    raw = np.fromfile(path, np.float32)
    if raw.size == 0 or raw.size % 4:
        raise ValueError(f"{path}: expected float32 x, y, z, reflectance records, got {raw.size} floats")
    return raw.reshape(-1, 4)[:, :3]


def _role(name: str) -> str:
    return "tuning" if name in TUNING_CASES else "validation"


def kitti_object_case(data_dir: Path, frame: str, beams: int = 64) -> DepthCase:
    """A KITTI object frame: colour image 2, its Velodyne scan (all rings, or every other for ``beams=32``)."""
    import cv2

    root = Path(data_dir) / "kitti" / "object"
    cal = read_kitti_object_calib(root / "calib" / f"{frame}.txt")
    path = root / "image_2" / f"{frame}.png"
    bgr = cv2.imread(str(path))
    if bgr is None:
        raise FileNotFoundError(f"{path}: cannot read the image")
    img = cv2.cvtColor(bgr, cv2.COLOR_BGR2RGB)
    pts = _read_velodyne(root / "velodyne" / f"{frame}.bin")
    if beams == 32:
        pts = keep_every_other_ring(pts)
    h, w = img.shape[:2]
    depth = project_points(pts, cal.P[2] @ cal.rect_from_velo, w, h)
    sparse, rows, cols, truth = hold_out(depth)
    name = f"kitti-object-{frame}-{beams}"
    return DepthCase(name, "kitti-object", beams, _role(name), sparse, img, rows, cols, truth)


def kitti_sequence_case(data_dir: Path, scan: str, beams: int = 64) -> DepthCase:
    """A scan of the KITTI raw lidar sequence in the rectified left colour camera (no image)."""
    kitti = Path(data_dir) / "kitti"
    cal = read_kitti_raw_calib(kitti / "raw_2011_09_26_calib")
    cam2 = cal.cameras[2]
    r_rect = np.eye(4)
    r_rect[:3, :3] = cal.cameras[0].R_rect
    image_from_velo = cam2.P_rect @ r_rect @ cal.cam00_from_velo
    pts = _read_velodyne(kitti / "lidar_sequence" / "velodyne" / f"{scan}.bin")
    if beams == 32:
        pts = keep_every_other_ring(pts)
    w, h = cam2.size_rect
    depth = project_points(pts, image_from_velo, w, h)
    sparse, rows, cols, truth = hold_out(depth)
    name = f"kitti-sequence-{scan}-{beams}"
    return DepthCase(name, "kitti-sequence", beams, _role(name), sparse, None, rows, cols, truth)


def middlebury_case() -> DepthCase:
    """The Middlebury motorcycle with lidar-like sampling (every 6th row, every 2nd column)."""
    import skimage.data

    left, _, disp = skimage.data.stereo_motorcycle()
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.zeros(disp.shape, np.float32)
    depth[valid] = MB_F_PX * MB_BASELINE_M / (disp[valid] + MB_DOFFS_PX)
    sampled = np.zeros_like(valid)
    sampled[::6, ::2] = True
    sparse = np.where(sampled & valid, depth, 0).astype(np.float32)
    rows, cols = np.nonzero(valid & ~sampled)
    return DepthCase(
        "middlebury-motorcycle",
        "middlebury",
        None,
        "validation",
        sparse,
        np.ascontiguousarray(left),
        rows,
        cols,
        depth[rows, cols].astype(np.float64),
        unit="px",
    )


def sim_case(width: int = 1280, height: int = 720, scan: int = 0) -> DepthCase:
    """The sim: one lidar scan projected into camera A, truth on every pixel of the exact depth render.

    ``extra["held_out"]`` holds a second truth: 10 % of the projected points held out as on the real data.
    """
    from teleview.depth.projection import project_scan
    from teleview.sim import MineDrift, SimConfig

    drift = MineDrift(SimConfig(seed=0, movers=(), boom=None).with_camera_size(width, height))
    s = drift.lidar_scan(scan)
    t = drift.scan_time_ns(scan)
    cam = drift.rig.camera("cam_a")
    frame = drift.camera_frame("cam_a", 0)
    gt = drift.ground_truth("cam_a", frame.capture_ns)
    lidar = next(iter(drift.rig.lidars))
    proj = project_scan(s.points, cam, drift.rig.camera_from_lidar("cam_a", lidar))
    rows, cols = np.nonzero(gt.depth > 0)
    sparse_h, hr, hc, ht = hold_out(proj.depth)
    return DepthCase(
        f"sim-{width}x{height}",
        "sim",
        drift.rig.lidars[lidar].beams,
        "validation",
        proj.depth,
        frame.image,
        rows,
        cols,
        gt.depth[rows, cols].astype(np.float64),
        extra={"held_out": (sparse_h, hr, hc, ht), "scan_ns": t},
    )


def real_cases(
    data_dir: Path, beams: tuple[int, ...] = (64, 32), sequence_scans: tuple[str, ...] = ()
) -> list:
    """Every real-lidar case under ``data_dir``: both KITTI object frames and the sequence scans (default: the
    first, a middle and the last), each at each of ``beams``."""
    root = Path(data_dir) / "kitti"
    frames = sorted(p.stem for p in (root / "object" / "velodyne").glob("*.bin"))
    scans = list(sequence_scans) or _sequence_pick(root / "lidar_sequence" / "velodyne")
    cases = []
    for b in beams:
        cases += [kitti_object_case(data_dir, f, b) for f in frames]
        cases += [kitti_sequence_case(data_dir, s, b) for s in scans]
    return cases


def _sequence_pick(folder: Path) -> list[str]:
    names = sorted(p.stem for p in folder.glob("*.bin"))
    if len(names) <= 3:
        return names
    return [names[0], names[len(names) // 2], names[-1]]


# -- methods and metrics ----------------------------------------------------------------------------------------
def _griddata(sparse: np.ndarray, kind: str, rows=None, cols=None) -> np.ndarray:
    from scipy.interpolate import griddata

    v, u = np.nonzero(sparse > 0)
    h, w = sparse.shape
    if rows is None:
        rr, cc = np.mgrid[0:h, 0:w]
        rows, cols = rr.ravel(), cc.ravel()
    vals = griddata((v, u), sparse[v, u], (rows, cols), method=kind)
    if kind == "linear":  # outside the samples' hull: nearest, so every pixel has a value
        bad = ~np.isfinite(vals)
        if bad.any():
            vals[bad] = griddata((v, u), sparse[v, u], (rows[bad], cols[bad]), method="nearest")
    out = np.zeros((h, w), np.float32)
    out[rows, cols] = vals
    return out


def run_method(case_sparse: np.ndarray, image: np.ndarray | None, method: str) -> np.ndarray:
    """Dense depth of one method on one input (a colour-free case gives ``guided`` a uniform grey image)."""
    if method in BASELINES:
        return _griddata(case_sparse, method)
    if image is None and method == "guided":
        image = np.full(case_sparse.shape + (3,), 128, np.uint8)
    return complete(case_sparse, image, method=method)


def _errors(case: DepthCase, dense: np.ndarray, rows, cols, truth) -> dict:
    est = dense[rows, cols].astype(np.float64)
    if case.unit == "px":
        d_est = np.where(est > 0, MB_F_PX * MB_BASELINE_M / np.maximum(est, 1e-6) - MB_DOFFS_PX, 0)
        d_true = MB_F_PX * MB_BASELINE_M / truth - MB_DOFFS_PX
        err = d_est - d_true
        return {
            "rmse_px": float(np.sqrt(np.mean(err**2))),
            "mae_px": float(np.mean(np.abs(err))),
            "bad1_share": float(np.mean(np.abs(err) > 1)),
            "off10_share": float(np.mean(np.abs(est - truth) > 0.1 * truth)),
            "points": int(truth.size),
        }
    err = est - truth
    return {
        "rmse_mm": float(np.sqrt(np.mean(err**2)) * 1e3),
        "mae_mm": float(np.mean(np.abs(err)) * 1e3),
        "off10_share": float(np.mean(np.abs(err) > 0.1 * truth)),
        "points": int(truth.size),
    }


def measure(case: DepthCase, methods: tuple[str, ...], repeat: int = 5) -> dict:
    """Errors and median time of each method on ``case``; teleview's methods timed side by side (interleaved,
    so a change in machine load hits all alike), the griddata baselines timed once each."""
    fns = {m: (lambda m=m: run_method(case.sparse, case.image, m)) for m in methods}
    outs = {m: f() for m, f in fns.items()}  # warm-up (numba compiles, caches fill)
    times: dict = {m: [] for m in methods}
    for k in range(repeat):
        for m, f in fns.items():
            if m in BASELINES and k > 0:
                continue
            t0 = time.perf_counter()
            outs[m] = f()
            times[m].append((time.perf_counter() - t0) * 1e3)
    result = {}
    for m in methods:
        r = _errors(case, outs[m], case.rows, case.cols, case.truth_m)
        r["ms"] = float(np.median(times[m]))
        if "held_out" in case.extra:
            sp, hr, hc, ht = case.extra["held_out"]
            dense = run_method(sp, case.image, m)
            held = _errors(case, dense, hr, hc, ht)
            r["held_out_rmse_mm"], r["held_out_mae_mm"] = held["rmse_mm"], held["mae_mm"]
            # where the sim's trouble sits: the lower 40 % of the image
            low = case.rows >= int(0.6 * case.sparse.shape[0])
            e = outs[m][case.rows[low], case.cols[low]].astype(np.float64) - case.truth_m[low]
            r["off10_share_lower_40pct"] = float(np.mean(np.abs(e) > 0.1 * case.truth_m[low]))
        result[m] = r
    return result


def evaluate(
    data_dir: Path | None,
    methods: tuple[str, ...],
    repeat: int = 5,
    sim_size: tuple[int, int] = (1280, 720),
    sequence_scans: tuple[str, ...] = (),
    progress=None,
) -> dict:
    """Every case measured with every method: ``{"cases": {name: {...}}, "summary": {...}}``."""
    cases: list[DepthCase] = []
    if data_dir is not None:
        cases += real_cases(data_dir, sequence_scans=sequence_scans)
    cases.append(middlebury_case())
    if sim_size is not None:
        cases.append(sim_case(*sim_size))
    out: dict = {"methods": list(methods), "hold_out_share": HOLD_OUT_SHARE, "seed": SEED, "cases": {}}
    for c in cases:
        if progress is not None:
            progress(c.name)
        out["cases"][c.name] = {
            "source": c.source,
            "beams": c.beams,
            "role": c.role,
            "colour": c.image is not None,
            "size": [int(c.sparse.shape[1]), int(c.sparse.shape[0])],
            "samples": int((c.sparse > 0).sum()),
            "results": measure(c, methods, repeat),
        }
    out["summary"] = summarise(out)
    return out


def summarise(result: dict) -> dict:
    """Mean RMSE, MAE and time per method over the real cases, grouped by beams and role."""
    groups: dict = {}
    for c in result["cases"].values():
        if c["source"] not in ("kitti-object", "kitti-sequence"):
            continue
        for key in (f"{c['beams']}-beam", f"{c['beams']}-beam {c['role']}"):
            g = groups.setdefault(key, {})
            for m, r in c["results"].items():
                g.setdefault(m, {"rmse_mm": [], "mae_mm": [], "ms": []})
                for k in ("rmse_mm", "mae_mm", "ms"):
                    g[m][k].append(r[k])
    return {
        key: {m: {k: float(np.mean(v)) for k, v in d.items()} | {"cases": len(d["ms"])} for m, d in g.items()}
        for key, g in groups.items()
    }


def format_report(result: dict) -> str:
    """The measurement as a plain-text table, one block per case."""
    methods = result["methods"]
    lines = []
    for name, c in result["cases"].items():
        px = c["source"] == "middlebury"
        head = f"{name} ({c['role']}, {'colour' if c['colour'] else 'no image'}, {c['samples']} samples)"
        lines.append(head)
        if px:
            lines.append(f"  {'method':<10} {'RMSE px':>9} {'MAE px':>8} {'>1px':>7} {'>10%':>7} {'ms':>8}")
        else:
            lines.append(f"  {'method':<10} {'RMSE mm':>9} {'MAE mm':>8} {'>10%':>7} {'ms':>8}")
        for m in methods:
            r = c["results"][m]
            if px:
                lines.append(
                    f"  {m:<10} {r['rmse_px']:9.3f} {r['mae_px']:8.3f} {r['bad1_share']:7.1%} "
                    f"{r['off10_share']:7.1%} {r['ms']:8.1f}"
                )
            else:
                extra = ""
                if "held_out_rmse_mm" in r:
                    extra = (
                        f"  lower 40 %: {r['off10_share_lower_40pct']:.1%} >10 %; held-out points "
                        f"{r['held_out_rmse_mm']:.0f} / {r['held_out_mae_mm']:.0f} mm"
                    )
                lines.append(
                    f"  {m:<10} {r['rmse_mm']:9.0f} {r['mae_mm']:8.0f} {r['off10_share']:7.1%} {r['ms']:8.1f}"
                    + extra
                )
    lines.append("mean over the real lidar cases")
    lines.append(f"  {'group':<22} {'method':<10} {'RMSE mm':>9} {'MAE mm':>8} {'ms':>8}")
    for key, g in result["summary"].items():
        for m in methods:
            r = g[m]
            lines.append(f"  {key:<22} {m:<10} {r['rmse_mm']:9.0f} {r['mae_mm']:8.0f} {r['ms']:8.1f}")
    return "\n".join(lines)
