"""Benchmark and evaluation of view generation (issue 3): writes benchmarks/results/pipeline.json.

    .venv/bin/python benchmarks/bench_pipeline.py [--quick]
    .venv/bin/python benchmarks/bench_pipeline.py --before REV [--rounds N] [--threads T]

Depth completion (guided vs IP-Basic, side by side, on Middlebury and KITTI), the temporal filter, occluder removal
and novel views on the sim against its exact renders, and the pipeline's per-stage speed at 1280x720 with two
cameras and a 64x1024 lidar, with the IP-Basic pipeline as the baseline in the same run. The machine's load
average is recorded before and after: other sessions share this machine's two cores.

``--before REV``: the pipeline's speed only, at git revision REV (its ``src`` exported to a temporary folder) and
at the working tree, alternated ``--rounds`` times (default 3) in fresh processes so that both see the same load;
writes benchmarks/results/pipeline_before_after.json. ``--threads T`` runs both with ``PipelineConfig(threads=T)``.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent

# one speed run (50 frames, guided, default config) in a fresh process; prints the per-stage medians and means
_SPEED = r"""
import json, numpy as np
from teleview.sim import MineDrift, SimConfig
from teleview.views import ViewPipeline, PipelineConfig, tune_allocator
tune_allocator()
drift = MineDrift(SimConfig(seed=0).with_camera_size(1280, 720))
inputs, nxt = [], 0
for seq in range(50):
    fr = {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}
    scan, t = None, max(f.capture_ns for f in fr.values())
    while drift.scan_time_ns(nxt + 1) <= t:
        nxt += 1
        scan = drift.lidar_scan(nxt - 1)
    inputs.append((fr, scan))
import os
threads = int(os.environ.get("TELEVIEW_BENCH_THREADS", "1"))
pipe = ViewPipeline(drift.rig, PipelineConfig(threads=threads))
rows = [pipe.process(fr, scan).stage_ms for fr, scan in inputs]
sf = np.array([scan is not None for _, scan in inputs])
print(json.dumps({k: {"median_ms": float(np.median([r[k] for r in rows])),
                      "mean_ms": float(np.mean([r[k] for r in rows])),
                      "scan_frame_median_ms": float(np.median([r[k] for r, s in zip(rows, sf) if s])),
                      "between_scans_median_ms": float(np.median([r[k] for r, s in zip(rows, sf) if not s]))}
                  for k in rows[0]}))
"""


def _git(*args: str) -> str:
    return subprocess.run(["git", *args], cwd=REPO, capture_output=True, text=True, check=True).stdout.strip()


def before_after(rev: str, rounds: int, threads: int = 1) -> dict:
    """Speed at ``rev`` and at the working tree, alternated in fresh processes."""
    import numpy as np

    from teleview.evaluation.views import machine_info

    out: dict = {
        "machine": machine_info(),
        "before_rev": _git("rev-parse", rev),
        "rounds": rounds,
        "pipeline_threads": threads,
    }
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "archive", rev, "src"], cwd=REPO, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        runs: dict = {"before": [], "after": []}
        for _ in range(rounds):
            for tag, src in (("before", Path(tmp) / "src"), ("after", REPO / "src")):
                load = os.getloadavg()[0]
                res = subprocess.run(
                    [sys.executable, "-c", _SPEED],
                    env=dict(os.environ, PYTHONPATH=str(src), TELEVIEW_BENCH_THREADS=str(threads)),
                    cwd=tmp,
                    capture_output=True,
                    text=True,
                    check=True,
                )
                r = json.loads(res.stdout.strip().splitlines()[-1])
                runs[tag].append({"loadavg_1min_at_start": load, "stages": r})
                print(tag, f"load {load:.2f}", f"total median {r['total']['median_ms']:.1f} ms", flush=True)
    out["runs"] = runs
    out["median_of_runs_ms"] = {
        tag: {k: float(np.median([r["stages"][k]["median_ms"] for r in rs])) for k in rs[0]["stages"]}
        for tag, rs in runs.items()
    }
    for kind in ("mean", "scan_frame_median", "between_scans_median"):
        out[f"{kind}_of_runs_ms"] = {
            tag: {k: float(np.median([r["stages"][k][f"{kind}_ms"] for r in rs])) for k in rs[0]["stages"]}
            for tag, rs in runs.items()
        }
    out["machine"]["loadavg_after"] = list(os.getloadavg())
    return out


def main() -> None:
    ap = argparse.ArgumentParser(
        description="View generation: quality against ground truth and per-stage speed at 1280x720.",
        epilog="Writes benchmarks/results/pipeline.json (or pipeline_quick.json, pipeline_before_after.json).",
    )
    ap.add_argument(
        "--quick", action="store_true", help="fewer frames and scans (a smoke run, not for quoting)"
    )
    ap.add_argument("--before", metavar="REV", help="speed only: git revision REV against the working tree")
    ap.add_argument("--rounds", type=int, default=3, help="with --before: alternations in fresh processes")
    ap.add_argument(
        "--threads",
        type=int,
        default=2,
        help="with --before: PipelineConfig(threads=T) for both (the default's 2)",
    )
    ap.add_argument(
        "--out", help="with --before: where to write (default benchmarks/results/pipeline_before_after.json)"
    )
    args = ap.parse_args()
    if args.before:
        result = before_after(args.before, args.rounds, args.threads)
        out = Path(args.out) if args.out else REPO / "benchmarks" / "results" / "pipeline_before_after.json"
        out.write_text(json.dumps(result, indent=2) + "\n")
        for tag in ("before", "after"):
            print(tag, {k: round(v, 1) for k, v in result["median_of_runs_ms"][tag].items()})
        print(f"wrote {out}")
        return
    from teleview.evaluation.views import format_table, run_all

    data = REPO.parent / "shared" / "data"
    result = run_all(data if (data / "PROVENANCE.md").exists() else None, quick=args.quick)
    out = REPO / "benchmarks" / "results" / ("pipeline_quick.json" if args.quick else "pipeline.json")
    out.write_text(json.dumps(result, indent=2) + "\n")
    print(format_table(result))
    print(f"wrote {out}")


if __name__ == "__main__":
    main()
