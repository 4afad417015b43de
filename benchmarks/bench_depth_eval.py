"""Benchmark of depth completion on real lidar: ``rings`` against IP-Basic (64 beams) and linear interpolation
(32 beams), with ``guided`` and nearest beside them, all measured in the same run.

Cases (see :mod:`teleview.evaluation.depth`): both KITTI object frames (with their colour image), three scans of the
KITTI raw lidar sequence (first, middle, last; projected through the raw calibration, no image), a 32-beam version
of each (every other beam ring kept), the Middlebury motorcycle with lidar-like sampling, and the sim at 1280x720.
On the lidar, 10 % of the projected points are held out (seed 0). The rings parameters were chosen on
kitti-object-000000-64 and kitti-sequence-000000-64 (role "tuning"); every other case is validation.

Written beside the numbers: the commit, the machine, the versions and the load. ``ratios`` holds, per real case,
rings / baseline for RMSE, MAE and time (below 1 = rings better or faster).

    .venv/bin/python benchmarks/bench_depth_eval.py [--repeat 11] [--out benchmarks/results/depth_eval.json]
"""

from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

sys.path.insert(0, str(Path(__file__).resolve().parent))

from common import environment, write  # noqa: E402

from teleview.evaluation.depth import evaluate, format_report  # noqa: E402

METHODS = ("rings", "guided", "ipbasic", "linear", "nearest")


def _ratios(result: dict) -> dict:
    out = {}
    for name, c in result["cases"].items():
        if c["source"] not in ("kitti-object", "kitti-sequence"):
            continue
        base = "ipbasic" if c["beams"] == 64 else "linear"
        r, b = c["results"]["rings"], c["results"][base]
        out[name] = {
            "baseline": base,
            "rmse": r["rmse_mm"] / b["rmse_mm"],
            "mae": r["mae_mm"] / b["mae_mm"],
            "time_vs_ipbasic": r["ms"] / c["results"]["ipbasic"]["ms"],
        }
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--repeat", type=int, default=11)
    ap.add_argument("--out", default="depth_eval")
    ap.add_argument(
        "--data",
        default=os.environ.get("TELEVIEW_DATA", str(Path(__file__).resolve().parents[2] / "shared" / "data")),
    )
    args = ap.parse_args()
    env = environment(("numpy", "numba", "opencv-contrib-python-headless", "scipy", "scikit-image"))
    result = evaluate(
        Path(args.data), METHODS, repeat=args.repeat, progress=lambda n: print("...", n, flush=True)
    )
    result["ratios"] = _ratios(result)
    result["environment"] = env
    result["load_average_after"] = os.getloadavg()
    path = write(Path(args.out).stem, result)
    print(format_report(result))
    print("wrote", path)


if __name__ == "__main__":
    main()
