"""Benchmark of ego-motion: lidar odometry on real KITTI scans, and motion compensation on the driving sim.

1. KISS-ICP lidar odometry on ``kitti/lidar_sequence`` (ten consecutive Velodyne scans of a car at about 7 m/s)
   against the sequence's poses: translation drift (% of distance travelled) and wall and CPU ms per scan.
2. The driving sim at 3 m/s (straight, and turning at 10 deg/s), lidar 10 Hz (100 ms sweep), the camera firing
   25 ms after the lidar faces forward: median reprojection error of the lidar's depth-edge points (and of all
   points) against where the camera truly sees them, drawn as if the rig stood still (before) and moved to the
   frame's capture time with the sim's exact poses (after). The baseline is the before figure, in the same run.

    .venv/bin/python benchmarks/bench_motion.py [--data ../shared/data] [--frames 6]
"""

from __future__ import annotations

import argparse
import os
import statistics
import sys
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(REPO / "benchmarks"))


def _obstacles():
    from teleview.sim import MoverConfig

    return (
        MoverConfig("parked", "vehicle", ((16.0, -1.2),), 0.0, (4.5, 2.0, 2.2)),
        MoverConfig("p1", "person", ((7.0, 1.5),), 0.0),
        MoverConfig("p2", "person", ((10.0, -1.6),), 0.0),
        MoverConfig("p3", "person", ((13.0, 0.4),), 0.0),
    )


def sim_case(speed_m_s: float, yaw_rate_deg_s: float, frames: int, offset_ms: float) -> dict:
    import numpy as np

    from teleview.evaluation.motion import sim_reprojection
    from teleview.sim import DriveConfig, MineDrift, SimConfig

    cfg = SimConfig(
        seed=0,
        boom=None,
        movers=_obstacles(),
        drive=DriveConfig(segments=((0.0, speed_m_s, yaw_rate_deg_s),)),
    )
    drift = MineDrift(cfg)
    period = drift.cfg.lidar.period_ns
    truth = drift.pose_trajectory(np.arange(0, frames + 3) * period)
    rows = []
    for seq in range(1, frames + 1):
        frame_ns = seq * period + period // 2 + round(offset_ms * 1e6)  # forward is mid-sweep
        rows.append(sim_reprojection(drift, "cam_a", seq, frame_ns, truth))

    def med(name):
        return statistics.median(getattr(r, name) for r in rows)

    return {
        "speed_m_s": speed_m_s,
        "yaw_rate_deg_s": yaw_rate_deg_s,
        "camera_after_lidar_faces_forward_ms": offset_ms,
        "sweep_ms": period * 1e-6,
        "frames": frames,
        "edge_points_per_frame": med("edge_points"),
        "points_per_frame": med("points"),
        "edge_reprojection_px": {"before": med("edge_before_px"), "after": med("edge_after_px")},
        "all_points_reprojection_px": {"before": med("all_before_px"), "after": med("all_after_px")},
        "frame_minus_point_time_ms (range in view)": rows[0].frame_minus_sweep_ms,
        "per_frame": [r.__dict__ for r in rows],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--data", type=Path, default=Path(os.environ.get("TELEVIEW_DATA", REPO.parent / "shared" / "data"))
    )
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()

    from common import environment, write

    from teleview.motion.evaluate import run_kitti_odometry

    env = environment(("numpy", "numba", "kiss-icp"))
    seq = args.data / "kitti" / "lidar_sequence"
    odo = run_kitti_odometry(seq)
    odo_raw = run_kitti_odometry(seq, vertical_correction=False)
    payload = {
        "benchmark": "motion",
        **env,
        "kitti_odometry": {
            "what": "kiss-icp on kitti/lidar_sequence (10 scans, 124k points each) against its poses",
            "distance_m": odo.drift.distance_m,
            "translation_drift_pct": odo.drift.drift_pct,
            "end_error_m": odo.drift.end_error_m,
            "path_length_error_pct": odo.drift.path_length_error_pct,
            "rotation_between_frames_fitted": odo.drift.rotation_fitted,
            "translation_drift_pct_without_elevation_correction": odo_raw.drift.drift_pct,
            "scan_ms": {
                "median": odo.median_scan_ms,
                "min": min(odo.scan_ms),
                "max": max(odo.scan_ms),
                "all": list(odo.scan_ms),
            },
            "scan_cpu_ms_median": statistics.median(odo.scan_cpu_ms),
            "targets": {"drift_pct": 1.0, "scan_ms": 100.0},
        },
        "sim_reprojection": {
            "straight": sim_case(3.0, 0.0, args.frames, 25.0),
            "turning": sim_case(3.0, 10.0, args.frames, 25.0),
            "target_edge_after_px": 0.5,
        },
        "load_average_after": os.getloadavg(),
    }
    path = write("motion", payload) if args.out is None else args.out
    if args.out is not None:
        import json

        args.out.write_text(json.dumps(payload, indent=2, default=float))
    k = payload["kitti_odometry"]
    print(f"KITTI odometry: drift {k['translation_drift_pct']:.2f} % of {k['distance_m']:.2f} m, "
          f"{k['scan_ms']['median']:.0f} ms/scan wall, {k['scan_cpu_ms_median']:.0f} ms CPU")  # fmt: skip
    for name, case in payload["sim_reprojection"].items():
        if isinstance(case, dict):
            e = case["edge_reprojection_px"]
            a = case["all_points_reprojection_px"]
            print(f"sim {name}: edges {e['before']:.2f} -> {e['after']:.3f} px, all {a['before']:.2f} -> "
                  f"{a['after']:.3f} px")  # fmt: skip
    print(f"wrote {path}")


if __name__ == "__main__":
    main()
