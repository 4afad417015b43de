"""The view pipeline on a moving machine: lidar depth in each camera with and without ego-motion compensation.

On the driving sim (exact poses, exact lidar ranges, each camera frame captured 40 ms after its sweep ends), per
camera: the median relative depth error of the projected lidar pixels against the sim's exact depth at the frame's
capture time, and the share off by more than 2 %; and the time compensation adds to the scan's projection stage
(once per scan; the frames between scans add nothing). Ground seeds (plane guesses) are left out.

    python benchmarks/bench_views_motion.py        # -> results/views_motion.json
"""

from __future__ import annotations

import statistics
import sys
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))

from common import environment, write  # noqa: E402

from teleview.motion import EgoMotion  # noqa: E402
from teleview.sensors import Frame  # noqa: E402
from teleview.sim import DriveConfig, MineDrift, SimConfig  # noqa: E402
from teleview.views import PipelineConfig, ViewPipeline  # noqa: E402

LAG_NS = 40_000_000
SCANS = range(3, 9)


def case(segments, width: int, height: int) -> dict:
    cfg = SimConfig(seed=0, boom=None, movers=(), drive=DriveConfig(segments=segments))
    drift = MineDrift(cfg.with_camera_size(width, height))
    times = np.arange(-5, 40) * 50_000_000
    pcfg = PipelineConfig(depth_scale=1.0, novel_scale=0.25)
    out: dict = {"segments": [list(s) for s in segments], "size": [width, height], "cameras": {}}
    project_ms = {"without": [], "with": []}
    errs: dict = {}
    for seq in SCANS:
        scan = drift.lidar_truth(seq)
        t = int(scan.time_ns.max()) + LAG_NS
        frames = {n: Frame(drift.render(n, t)[0], n, t, seq) for n in drift.rig.cameras}
        for label, ego in (("without", None), ("with", EgoMotion(poses=drift.pose_trajectory(times)))):
            pipe = ViewPipeline(drift.rig, pcfg, warm_up=label == "with" and seq == SCANS[0], ego=ego)
            pipe.enabled["ground"] = False
            res = pipe.process(frames, scan)
            project_ms[label].append(res.stage_ms["project"])
            for n in drift.rig.cameras:
                sparse, truth = pipe.products.sparse[n], drift.ground_truth(n, t).depth
                ok = (sparse > 0) & (truth > 0)
                errs.setdefault((n, label), []).append(np.abs(sparse[ok] - truth[ok]) / truth[ok])
    for n in drift.rig.cameras:
        row = {}
        for label in ("without", "with"):
            e = np.concatenate(errs[(n, label)])
            row[label] = {"median_rel_error": float(np.median(e)), "share_over_2pct": float(np.mean(e > 0.02))}
        out["cameras"][n] = row
    out["project_stage_ms_median"] = {k: statistics.median(v) for k, v in project_ms.items()}
    out["added_ms_per_scan"] = out["project_stage_ms_median"]["with"] - out["project_stage_ms_median"]["without"]
    return out


def main() -> None:
    result = {
        "benchmark": "views_motion",
        "what": __doc__.split("\n\n")[0],
        "camera_lag_after_sweep_ms": LAG_NS / 1e6,
        "scans": list(SCANS),
        "cases": {
            "straight_3m_s": case(((0.0, 3.0, 0.0),), 320, 180),
            "turning_3m_s_6deg_s": case(((0.0, 3.0, 6.0),), 320, 180),
        },
    }
    result.update(environment(("numpy", "numba")))
    path = write("views_motion", result)
    for name, c in result["cases"].items():
        for cam, row in c["cameras"].items():
            print(
                f"{name:22s} {cam}: median {100 * row['without']['median_rel_error']:.2f} % -> "
                f"{100 * row['with']['median_rel_error']:.2f} %, over 2 %: {100 * row['without']['share_over_2pct']:.1f} % -> "
                f"{100 * row['with']['share_over_2pct']:.1f} %"
            )
        print(f"   projection per scan {c['project_stage_ms_median']} (added {c['added_ms_per_scan']:.2f} ms)")
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
