"""Transport latency benchmark (issue 9): capture -> decoded at the display node on loopback.

Runs, each node its own process as with ``teleview stream up``:
  one_720p      1 camera 1280x720 @ 25 fps, camera -> display
  four_480p     4 cameras 640x480 @ 25 fps at once
  cloud_relay   1 camera 1280x720 through a cloud node that relays (no decode)
  cloud_transcode  the same through a cloud node that decodes and re-encodes
and, in the same run, the baseline: teleview's encoder and decoder settings in one all-C gst-launch pipeline (no
processes, no sockets, no Python), whose source-to-sink latency is the codec floor.

Writes benchmarks/results/transport.json and benchmarks/results/transport_cumulative.png (the thesis-style figure:
cumulative latency per stage, mean line, frames as dots). Goals (issue 9) are evaluated in the JSON, not asserted.

``--before REV``: every configuration also runs with the nodes of git revision REV (its ``src`` exported to a
temporary folder and put first on the node processes' PYTHONPATH), alternated with the working tree's in each
repeat so that both see the same load; the JSON's ``before_after`` block compares them. Each run also records how
late the machine woke a sleeping thread meanwhile (``machine_stalls``: other sessions' load), and where every
frame that left an encoder but never reached the display went (``frames_lost_where``).

Usage: .venv/bin/python benchmarks/bench_transport.py [--seconds 10] [--repeats 3] [--before REV]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import tempfile
import time
from pathlib import Path

from rich.progress import Progress

from teleview.transport.bench import (
    BenchConfig,
    encoder_frame_costs,
    machine_info,
    plot_cumulative,
    run_baseline,
    run_bench,
)
from teleview.transport.pipelines import Codec

OUT = Path(__file__).resolve().parent / "results"
REPO = OUT.parent.parent


def _export_src(rev: str, into: Path) -> tuple[str, Path]:
    """``src`` of git revision ``rev`` under ``into``; returns (full commit hash, the src folder)."""
    full = subprocess.run(
        ["git", "rev-parse", rev], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.strip()
    archive = subprocess.run(["git", "archive", full, "src"], cwd=REPO, capture_output=True, check=True)
    subprocess.run(["tar", "-x", "-C", str(into)], input=archive.stdout, check=True)
    return full, into / "src"


def summarize_one(rs: list[dict]) -> dict:
    """Per-repeat medians and p99s of capture -> decoded, frames lost and where, stalls, load."""
    return {
        "medians": [r["capture_to_decoded_ms"]["median"] for r in rs],
        "p99s": [r["capture_to_decoded_ms"]["p99"] for r in rs],
        "frames_sent": sum(r["frames_sent"] for r in rs),
        "frames_lost": sum(r["frames_lost"] for r in rs),
        "receiver_dropped": sum(
            s.get("receiver_dropped", 0) for r in rs for s in r["display_stats"].values()
        ),
        "machine_stalls_over_20ms": [r["machine_stalls"].get("stalls_over_20ms") for r in rs],
        "loadavg_1min_before": [r["machine"]["loadavg_1_5_15_before"][0] for r in rs],
    }


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--seconds", type=float, default=10.0, help="measured seconds per run (after 2 s warm-up)"
    )
    ap.add_argument(
        "--repeats", type=int, default=3, help="runs of each configuration, interleaved (machine noise)"
    )
    ap.add_argument("--out", type=Path, default=OUT / "transport.json")
    ap.add_argument("--before", metavar="REV", help="also run the nodes of this git revision, alternated")
    ap.add_argument(
        "--quick", action="store_true", help="a smoke run: 3 s, one repeat, no baseline (not for the JSON)"
    )
    ap.add_argument(
        "--only",
        help="comma-separated configurations to run (one_720p, four_480p, cloud_relay, cloud_transcode); "
        "the goals need all four",
    )
    args = ap.parse_args()
    if args.quick:
        args.seconds, args.repeats = 3.0, 1
    tmp = tempfile.TemporaryDirectory(prefix="teleview-before-")
    variants = {"after": None}
    before_rev = None
    if args.before:
        before_rev, before_src = _export_src(args.before, Path(tmp.name))
        variants = {"before": {"PYTHONPATH": str(before_src)}, "after": None}
    runs = {
        "one_720p": BenchConfig(1, 1280, 720, 25, args.seconds),
        "four_480p": BenchConfig(4, 640, 480, 25, args.seconds, bitrate_kbps=2000),
        "cloud_relay": BenchConfig(1, 1280, 720, 25, args.seconds, cloud=True),
        "cloud_transcode": BenchConfig(1, 1280, 720, 25, args.seconds, cloud=True, transcode=True),
    }
    if args.only:
        unknown = set(args.only.split(",")) - set(runs)
        if unknown:
            ap.error(f"--only: unknown configuration(s) {sorted(unknown)}; known: {list(runs)}")
        runs = {k: v for k, v in runs.items() if k in args.only.split(",")}
    results = {name: [] for name in runs}
    before = {name: [] for name in runs}
    t0 = time.time()
    with Progress() as prog:
        task = prog.add_task("transport bench", total=len(runs) * args.repeats * len(variants) + 4)
        # interleaved (configurations, and before/after within each), so a burst of load on the shared machine
        # hits all alike
        for rep in range(args.repeats):
            for name, cfg in runs.items():
                for tag, env in variants.items():
                    prog.update(task, description=f"{name} {tag} #{rep + 1}")
                    res = run_bench(cfg, env=env)
                    res["variant"] = tag
                    if rep > 0 or tag == "before":  # per-frame values: the first 'after' repeat (the figure)
                        for st in res["stages"]:
                            st.pop("frames_ms", None)
                    (results if tag == "after" else before)[name].append(res)
                    prog.advance(task)
        prog.update(task, description="baseline")
        partial = args.quick or args.only
        baseline = (
            {}
            if partial
            else {
                "720p": run_baseline(1280, 720, 25, args.seconds),
                "480p": run_baseline(640, 480, 25, args.seconds),
                # a smaller rate-control buffer: keyframes capped near 30 KB, P-frames larger
                "720p_vbv80": run_baseline(1280, 720, 25, args.seconds, Codec(vbv_buf_ms=80)),
            }
        )
        prog.advance(task, 3)
        prog.update(task, description="encoder frame costs")
        encoder_vbv = None if partial else encoder_frame_costs()
        prog.advance(task)
    tmp.cleanup()

    import numpy as np

    def dec(name, key="median", res=None):
        """Median over the repeats of each run's capture->decoded median (or p99)."""
        return float(np.median([r["capture_to_decoded_ms"][key] for r in (res or results)[name]]))

    def lost(name, res=None):
        return sum(r["frames_lost"] for r in (res or results)[name])

    if partial and args.only:  # some configurations: their before/after only, no goals
        doc = {
            "benchmark": "transport (partial: --only)",
            "machine": machine_info(),
            "wall_s": round(time.time() - t0, 1),
            "before_rev": before_rev,
            "per_configuration": {
                name: {
                    "after": {k: v for k, v in summarize_one(results[name]).items()},
                    "before": {k: v for k, v in summarize_one(before[name]).items()} if before_rev else None,
                }
                for name in runs
            },
            "runs": results,
            "runs_before": before,
        }
        args.out.write_text(json.dumps(doc, indent=1))
        for name, v in doc["per_configuration"].items():
            print(
                name,
                json.dumps(
                    {t: {k: v[t][k] for k in ("medians", "p99s", "frames_lost")} if v[t] else None for t in v}
                ),
            )
        print(f"wrote {args.out}")
        return
    four_sent = sum(r["frames_sent"] for r in results["four_480p"])
    four_recv = sum(r["frames_received"] for r in results["four_480p"])
    goals = {
        "one_720p_median_le_10ms": dec("one_720p") <= 10,
        "one_720p_p99_le_25ms": dec("one_720p", "p99") <= 25,
        "four_480p_median_le_15ms": dec("four_480p") <= 15,
        "four_480p_p99_le_40ms": dec("four_480p", "p99") <= 40,
        "four_480p_no_frame_lost": four_recv == four_sent and lost("four_480p") == 0,
        "cloud_relay_adds_le_10ms_median": dec("cloud_relay") - dec("one_720p") <= 10,
        "cloud_transcode_adds_le_10ms_median": dec("cloud_transcode") - dec("one_720p") <= 10,
    }

    def summarize(results):
        return {
            name: {
                "capture_to_decoded_ms_median": dec(name, res=results),
                "capture_to_decoded_ms_p99": dec(name, "p99", results),
                "per_repeat_capture_to_decoded_ms": [
                    {k: r["capture_to_decoded_ms"][k] for k in ("median", "p99", "n")} for r in rs
                ],
                "per_repeat_capture_to_delivered_rgb_ms_median": [r["end_to_end_ms"]["median"] for r in rs],
                "frames_sent": sum(r["frames_sent"] for r in rs),
                "frames_received": sum(r["frames_received"] for r in rs),
                "frames_dropped_at_encoder": sum(r["frames_dropped_at_encoder"] for r in rs),
                "lost_packets": sum(r["lost_packets"] for r in rs),
                "frames_lost": sum(r["frames_lost"] for r in rs),
                "receiver_dropped": sum(
                    s.get("receiver_dropped", 0) for r in rs for s in r["display_stats"].values()
                ),
                "machine_stalls_over_20ms": [r["machine_stalls"].get("stalls_over_20ms") for r in rs],
                "machine_late_wakeup_ms_p99": [r["machine_stalls"].get("late_ms_p99") for r in rs],
            }
            for name, rs in results.items()
        }

    summary = summarize(results)
    ratios = {
        "one_720p_vs_allC_720p_median": dec("one_720p") / baseline["720p"]["source_to_sink_ms"]["median"]
        if baseline
        else None,
        "four_480p_vs_allC_480p_median": dec("four_480p") / baseline["480p"]["source_to_sink_ms"]["median"]
        if baseline
        else None,
        "cloud_relay_added_ms_median": dec("cloud_relay") - dec("one_720p"),
        "cloud_transcode_added_ms_median": dec("cloud_transcode") - dec("one_720p"),
    }
    before_after = None
    if before_rev:
        before_after = {
            "before_rev": before_rev,
            "summary_before": summarize(before),
            "capture_to_decoded_ms": {
                name: {
                    "before_median": dec(name, res=before),
                    "after_median": dec(name),
                    "before_p99": dec(name, "p99", before),
                    "after_p99": dec(name, "p99"),
                    "before_frames_lost": lost(name, before),
                    "after_frames_lost": lost(name),
                }
                for name in runs
            },
            "cloud_transcode_added_ms_median": {
                "before": dec("cloud_transcode", res=before) - dec("one_720p", res=before),
                "after": dec("cloud_transcode") - dec("one_720p"),
            },
            "runs_before": before,
        }
    doc = {
        "benchmark": "transport",
        "machine": machine_info(),
        "wall_s": round(time.time() - t0, 1),
        "summary": summary,
        "baseline_all_c_pipeline": baseline,
        # x264enc alone per rate-control buffer: keyframe / P-frame encode time and size (pattern, pattern + noise)
        "encoder_vbv": encoder_vbv,
        "ratios_and_deltas": ratios,
        "goals": goals,
        "runs": results,
        "before_after": before_after,
        "note": "machine shared with other sessions: see loadavg in each run's machine block; summary values are "
        "medians over the repeats of each run's median / p99",
    }
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(doc, indent=1))
    plot_cumulative([results[n][0] for n in runs], args.out.with_name("transport_cumulative.png"))
    for name, s in summary.items():
        per = [round(x["median"], 1) for x in s["per_repeat_capture_to_decoded_ms"]]
        print(
            f"{name:16s} capture->decoded median {s['capture_to_decoded_ms_median']:6.2f} ms  "
            f"p99 {s['capture_to_decoded_ms_p99']:6.2f} ms  frames {s['frames_received']}/{s['frames_sent']}  "
            f"(medians per repeat {per})"
        )
    for k, b in baseline.items():
        print(
            f"baseline all-C {k}: median {b['source_to_sink_ms']['median']:.2f} ms p99 {b['source_to_sink_ms']['p99']:.2f}"
        )
    if before_after:
        for name, v in before_after["capture_to_decoded_ms"].items():
            print(
                f"{name:16s} before/after median {v['before_median']:6.2f} / {v['after_median']:6.2f} ms  "
                f"p99 {v['before_p99']:6.2f} / {v['after_p99']:6.2f} ms  "
                f"frames lost {v['before_frames_lost']} / {v['after_frames_lost']}"
            )
    print(json.dumps(goals, indent=1))
    print(f"wrote {args.out}")


if __name__ == "__main__":
    main()
