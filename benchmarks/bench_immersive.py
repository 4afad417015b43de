"""Immersive mode: control latency (key press to the first presented frame showing the vehicle moved) and the page's
frame time, in Debian's Chromium (Playwright, WebGL on SwiftShader) against the real server on loopback.

Measured in the page: the input time is the keydown handler's; the motion is the first presented stereo frame whose
state has applied that command and whose vehicle pose differs from the pose shown at the input. Side by side in the
same run:

- ``wake``: the server renders as soon as a command changes (the default);
- ``fixed_tick``: the baseline, frames rendered only on the camera's fixed ticks;
- the WebSocket ping round trip (the transport's floor) and the capture-to-screen video latency of the same frames;
- the frame time of an idle page's animation loop in the same browser (the display's own floor);
- the page's frame time when it draws every display frame (``?render=always``: what continuous head motion costs;
  the preview otherwise draws only when a video frame, the head or the AR changed);
- where each stereo frame's time went (the page's per-frame trace: capture to server send, send to arrival, arrival
  to decoded, decoded to drawn into the texture, to the display frame that draws it, its drawing).

``--source SOURCE`` (e.g. ``sim:width=640,height=360``) measures the immersive mode on that source's stereo pair
instead: the stereo frames the page presents per second (each draws both eyes on their spheres, with the AR of the
frame), per AR mode, beside the rate the server sends and the source's camera rate, and the share of presented
frames whose AR is in both eyes. The rate is the frames presented in the window over the span of their capture
times (at a camera's own rate when none is lost), and beside it over the window's wall-clock time; writes ``results/<name>.json`` (default ``immersive_source``).

``--before REV`` measures the control latency of the code at git revision REV (its ``src`` exported to a temporary
folder: the server and the page it serves) and of the working tree, in fresh processes alternated round by round
(``--rounds``), and writes ``results/<name>_before_after.json``.

    python benchmarks/bench_immersive.py [--presses 20] [--width 320 --height 180 --rate 20 --scale 0.5]
        -> results/immersive.json
    python benchmarks/bench_immersive.py --width 480 --height 270 --scale 1 --name immersive_full_scale
        -> results/immersive_full_scale.json
    python benchmarks/bench_immersive.py --before REV --rounds 3 --presses 10 --width 480 --height 270 --scale 1 \
        --name immersive_full_scale -> results/immersive_full_scale_before_after.json
"""

from __future__ import annotations

import argparse
import json
import os
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parent.parent
sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(REPO / "tests"))

from common import environment, write  # noqa: E402
from console_harness import RunningServer, browser_page  # noqa: E402

from teleview.console.immersive_app import make_immersive  # noqa: E402

GOAL_MS = 150.0
VIEWPORT = (960, 540)


class _Running(RunningServer):
    def __init__(self, **kw):
        super().__init__(make_immersive(port=0, **kw))


def _stats(values: list[float]) -> dict:
    if not values:
        return {"n": 0}
    s = sorted(values)
    return {
        "n": len(s),
        "median": round(statistics.median(s), 2),
        "p10": round(s[int(0.1 * (len(s) - 1))], 2),
        "p90": round(s[int(0.9 * (len(s) - 1))], 2),
        "min": round(s[0], 2),
        "max": round(s[-1], 2),
    }


def _idle_frame_ms(page) -> dict:
    page.goto("about:blank")
    times = page.evaluate(
        """() => new Promise((done) => { const t = []; const f = (now) => { t.push(now);
             if (t.length < 121) requestAnimationFrame(f); else done(t); }; requestAnimationFrame(f); })"""
    )
    return _stats([b - a for a, b in zip(times, times[1:], strict=False)])


#: the page's per-frame trace (server-clock ms): consecutive stages of each stereo frame
TRACE_STAGES = (
    ("capture_to_sent", "capture", "sent"),
    ("sent_to_arrived", "sent", "arrived"),
    ("arrived_to_decoded", "arrived", "decoded"),
    ("decoded_to_drawn", "decoded", "drawn"),
    ("drawn_to_display_frame", "drawn", "raf"),
    ("display_frame_draw", "raf", "presented"),
    ("capture_to_presented", "capture", "presented"),
)


def _trace_breakdown(trace: list) -> dict:
    """Median and p90 of each stage over the frames the page presented (empty for a page without the trace)."""
    rows = [t for _, t in trace if "presented" in t]
    out = {}
    for name, a, b in TRACE_STAGES:
        vals = [t[b] - t[a] for t in rows if a in t and b in t]
        st = _stats(vals)
        out[name] = {k: st[k] for k in ("n", "median", "p90") if k in st}
    return out


_PAGE_STATE = """() => { const st = window.immersive.state; return { control: st.controlLatency,
   control_next: st.controlLatencyNextFrame || null, video: st.videoLatency, frame: st.frameMs,
   render: st.renderMs, rtt: st.clock.bestRtt, presented: st.presented, rendered: st.rendered ?? null,
   errors: st.errors, skipped: st.skipped, split: st.controlSplit,
   trace: st.trace ? [...st.trace.entries()] : [] }; }"""


def measure(page, args, wake: bool, query: str = "") -> dict:
    with _Running(width=args.width, height=args.height, rate_hz=args.rate, wake_on_input=wake) as app:
        page.goto(app.url + f"?scale={args.scale}{query}")
        page.wait_for_function(
            "window.immersive && window.immersive.summary().presented > 10", timeout=60_000
        )
        time.sleep(2.0)  # warm-up: clock sync, decoder settled
        n0 = len(page.evaluate("window.immersive.summary().control_latency_ms"))
        for k in range(args.presses):
            key = "w" if k % 2 == 0 else "s"  # forward, then back: the vehicle stays in the arena
            page.keyboard.down(key)
            time.sleep(0.6)
            page.keyboard.up(key)
            time.sleep(0.6)
        s = page.evaluate(_PAGE_STATE)
        snap = app.server.snapshot()
    return {
        "load_average_1min_after": round(os.getloadavg()[0], 2),
        "control_latency_ms": _stats(s["control"][n0:]),
        "control_latency_to_next_display_frame_ms": (
            _stats(s["control_next"][n0:]) if s["control_next"] is not None else None
        ),
        "control_input_to_capture_ms": _stats([a for a, _ in s["split"][n0:]]),
        "control_capture_to_screen_ms": _stats([b for _, b in s["split"][n0:]]),
        "video_latency_ms": _stats(s["video"]),
        "frame_ms": _stats(s["frame"]),
        "render_cpu_ms": _stats(s["render"]),
        "ws_rtt_best_ms": round(s["rtt"], 3),
        "frames_presented": s["presented"],
        "display_frames_drawn": s["rendered"],
        "stages_ms": _trace_breakdown(s["trace"]),
        "server_render_ms": snap.get("task", {}).get("render_ms"),
        "_raw": {
            "control": s["control"][n0:],
            "control_next": (s["control_next"] or [])[n0:],
            "frame": s["frame"],
        },
        "decoder_errors": s["errors"],
        "chunks_skipped": s["skipped"],
        "server_stream": snap["streams"][0],
        "control_errors": snap["control_errors"],
    }


def _three_version() -> str:
    return json.loads((REPO / "node_modules/three/package.json").read_text())["version"]


def _worker(args) -> None:
    """One control-latency measurement (wake on input) with whatever ``teleview`` is on PYTHONPATH; JSON out."""
    import teleview

    with browser_page(VIEWPORT) as page:
        r = measure(page, args, wake=True)
        r["chromium"] = page.context.browser.version if page.context.browser else None
    r["teleview_from"] = str(Path(teleview.__file__).resolve().parent)
    print("RESULT " + json.dumps(r))


def _pooled(runs: list[dict], key: str) -> list[float]:
    return [x for r in runs for x in r["_raw"].get(key, [])]


def before_after(args) -> dict:
    """Control latency at ``args.before`` and in the working tree, in fresh processes, alternated per round (the
    order flips each round so that neither always runs first)."""
    rev = subprocess.run(
        ["git", "rev-parse", args.before], cwd=REPO, capture_output=True, text=True, check=True
    ).stdout.strip()
    runs: dict[str, list[dict]] = {"before": [], "after": []}
    with tempfile.TemporaryDirectory() as tmp:
        archive = subprocess.run(["git", "archive", rev, "src"], cwd=REPO, capture_output=True, check=True)
        subprocess.run(["tar", "-x", "-C", tmp], input=archive.stdout, check=True)
        srcs = {"before": Path(tmp) / "src", "after": REPO / "src"}
        for k in range(args.rounds):
            for tag in ("before", "after") if k % 2 == 0 else ("after", "before"):
                load = os.getloadavg()[0]
                cmd = [sys.executable, __file__, "--worker"]
                for opt in ("presses", "width", "height", "rate", "scale"):
                    cmd += [f"--{opt}", str(getattr(args, opt))]
                res = subprocess.run(
                    cmd,
                    env=dict(
                        os.environ,
                        PYTHONPATH=str(srcs[tag]),
                        TELEVIEW_NODE_MODULES=str(REPO / "node_modules"),
                    ),
                    cwd=REPO,
                    capture_output=True,
                    text=True,
                    timeout=600,
                )
                lines = [ln for ln in res.stdout.splitlines() if ln.startswith("RESULT ")]
                if res.returncode or not lines:
                    raise RuntimeError(f"{tag} run failed ({res.returncode}):\n{res.stderr[-3000:]}")
                r = json.loads(lines[-1][7:])
                r["load_average_1min_at_start"] = round(load, 2)
                r["round"] = k
                if not r["teleview_from"].startswith(str(srcs[tag])):
                    raise RuntimeError(
                        f"{tag} run imported teleview from {r['teleview_from']}, not {srcs[tag]}"
                    )
                runs[tag].append(r)
                print(
                    f"round {k} {tag}: load {load:.2f}, control median {r['control_latency_ms'].get('median')} ms",
                    flush=True,
                )
    out = {"before_rev": rev, "rounds": args.rounds, "presses_per_round": args.presses}
    for tag, rs in runs.items():
        pooled = {key: _stats(_pooled(rs, key)) for key in ("control", "control_next", "frame")}
        out[tag] = {
            "control_latency_ms": pooled["control"],
            "control_latency_to_next_display_frame_ms": pooled["control_next"]
            if pooled["control_next"]["n"]
            else None,
            "frame_ms": pooled["frame"],
            "per_round_control_median_ms": [r["control_latency_ms"].get("median") for r in rs],
            "runs": [{k: v for k, v in r.items() if k != "_raw"} for r in rs],
        }
    b, a = out["before"]["control_latency_ms"].get("median"), out["after"]["control_latency_ms"].get("median")
    out["ratio_control_latency_before_over_after"] = round(b / a, 3) if a and b else None
    out["meets_goal_after"] = a is not None and a <= GOAL_MS
    return out


FPS_GOAL = 25.0
#: (stereo frames presented, capture time of the last one presented, us)
_PRESENTED = """(() => {
  const s = window.immersive.state;
  let ts = 0;
  for (const [k, t] of s.trace) if (t.presented && k > ts) ts = k;
  return [s.presented, ts];
})()"""


def measure_source(page, args) -> dict:
    """Per-eye presented frame rate on a live source's pair, per AR mode (A1, A3), over ``args.seconds`` each."""
    from teleview.sources import open_source

    src = open_source(args.source, realtime=True)
    camera_hz = max(spec.rate_hz for spec in src.rig.cameras.values())
    server = make_immersive(source=src, port=0, source_name=args.source)
    out = {"camera_rate_hz": camera_hz, "modes": {}}
    with RunningServer(server) as app:
        page.goto(app.url + f"?scale={args.scale}")
        page.wait_for_function(
            "window.immersive && window.immersive.summary().presented > 10", timeout=90_000
        )
        time.sleep(3.0)  # warm-up
        for aug in ("A1", "A3"):
            page.select_option("#augmentation", aug)
            time.sleep(1.0)
            p0, c0 = page.evaluate(_PRESENTED)
            f0 = app.server.snapshot()["streams"][0]["frames"]
            both = total = 0
            t0 = time.monotonic()
            while time.monotonic() - t0 < args.seconds:
                a = page.evaluate("window.immersive.summary().anchors")
                total += 1
                both += bool(a and a.get("left") and a.get("right"))
                time.sleep(0.25)
            dt = time.monotonic() - t0
            p1, c1 = page.evaluate(_PRESENTED)
            snap = app.server.snapshot()
            s = page.evaluate(_PAGE_STATE)
            out["modes"][aug] = {
                # the frames presented in the window over the capture times they span: the wall-clock count
                # below is one frame off whenever a frame is in flight at either end (+-0.1 fps in 10 s)
                "page_presented_fps_per_eye": round((p1 - p0) / ((c1 - c0) / 1e6), 2),
                "page_presented_fps_per_eye_wall_clock": round((p1 - p0) / dt, 2),
                "server_sent_fps": round((snap["streams"][0]["frames"] - f0) / dt, 2),
                "ar_in_both_eyes_share": round(both / max(total, 1), 3),
                "frame_ms": _stats(s["frame"]),
                "render_cpu_ms": _stats(s["render"]),
                "video_latency_ms": _stats(s["video"]),
                "decoder_errors": s["errors"],
                "depth_ms_median": snap["task"]["depth_ms"],
                "load_average_1min_after": round(os.getloadavg()[0], 2),
            }
        out["server"] = {k: v for k, v in snap.items() if k in ("streams", "control_errors", "task")}
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--presses", type=int, default=20)
    ap.add_argument("--width", type=int, default=320, help="per-eye width, px")
    ap.add_argument("--height", type=int, default=180, help="per-eye height, px")
    ap.add_argument("--rate", type=float, default=20.0, help="camera rate, Hz")
    ap.add_argument("--scale", type=float, default=0.5, help="the page's render scale (?scale=)")
    ap.add_argument("--name", default="immersive", help="results/<name>.json")
    ap.add_argument(
        "--before", metavar="REV", help="also measure git revision REV, alternated with this tree"
    )
    ap.add_argument("--rounds", type=int, default=3, help="with --before: rounds of (before, after)")
    ap.add_argument("--source", help="measure the immersive mode on this source's stereo pair")
    ap.add_argument("--seconds", type=float, default=10.0, help="with --source: seconds per AR mode")
    ap.add_argument("--worker", action="store_true", help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.worker:
        _worker(args)
        return
    env = environment(("numpy", "numba", "aiohttp", "playwright"))
    env["versions"]["three"] = _three_version()
    settings = {k: v for k, v in vars(args).items() if k != "worker"}
    settings |= {"viewport": VIEWPORT, "sbs_preview": True, "augmentation": "A1"}
    if args.source:
        name = args.name if args.name != "immersive" else "immersive_source"
        with browser_page(VIEWPORT) as page:
            env["versions"]["chromium"] = page.context.browser.version if page.context.browser else None
            res = measure_source(page, args)
        worst = min(m["page_presented_fps_per_eye"] for m in res["modes"].values())
        out = {
            "what": "immersive mode on a source's stereo pair: stereo frames presented per second in the desktop "
            "preview (side by side; each presented frame draws both eyes with its AR), Chromium + SwiftShader, "
            "loopback",
            "settings": {
                "source": args.source,
                "scale": args.scale,
                "viewport": VIEWPORT,
                "seconds": args.seconds,
            },
            "goal_fps_per_eye": FPS_GOAL,
            "worst_mode_fps_per_eye": worst,
            "meets_goal": worst >= FPS_GOAL,
            # the baseline in the same run: what the source itself offers
            "ratio_presented_over_camera_rate": round(worst / res["camera_rate_hz"], 3),
            **res,
            **env,
        }
        path = write(name, out)
        for aug, m in res["modes"].items():
            print(
                f"{aug}: page {m['page_presented_fps_per_eye']} fps per eye, server {m['server_sent_fps']} fps, "
                f"AR in both eyes {m['ar_in_both_eyes_share']:.0%}, frame {m['frame_ms'].get('median')} ms"
            )
        print(f"camera {res['camera_rate_hz']} Hz; meets {FPS_GOAL} fps: {out['meets_goal']}; wrote {path}")
        return
    if args.before:
        env["load_average_at_start"] = env.pop("load_average")
        ba = before_after(args)
        out = {
            "what": "control latency (key to visible motion), loopback, Chromium + SwiftShader: the code at "
            "before_rev against the working tree, fresh processes, alternated per round",
            "settings": settings,
            "goal_control_latency_median_ms": GOAL_MS,
            **ba,
            **env,
            "load_average_at_end": os.getloadavg(),
        }
        path = write(f"{args.name}_before_after", out)
        for tag in ("before", "after"):
            print(
                f"{tag}: control {out[tag]['control_latency_ms']}, rounds {out[tag]['per_round_control_median_ms']}"
            )
        print(f"before/after {out['ratio_control_latency_before_over_after']}; wrote {path}")
        return
    with browser_page(VIEWPORT) as page:
        env["versions"]["chromium"] = page.context.browser.version if page.context.browser else None
        idle = _idle_frame_ms(page)
        wake = measure(page, args, wake=True)
        fixed = measure(page, args, wake=False)
        always = measure(page, args, wake=True, query="&render=always")
    med = wake["control_latency_ms"].get("median")
    out = {
        "what": "control latency (key to visible motion) and page frame time, loopback, Chromium + SwiftShader",
        "settings": settings,
        "goal_control_latency_median_ms": GOAL_MS,
        "meets_goal": med is not None and med <= GOAL_MS,
        "wake": wake,
        "fixed_tick_baseline": fixed,
        "draw_every_display_frame": always,
        "idle_page_frame_ms": idle,
        "ratio_control_latency_fixed_over_wake": (
            round(fixed["control_latency_ms"]["median"] / med, 3)
            if med and fixed["control_latency_ms"]["n"]
            else None
        ),
        **env,
    }
    for r in (wake, fixed, always):
        r.pop("_raw", None)
    path = write(args.name, out)
    print(json.dumps({k: out[k] for k in ("meets_goal", "ratio_control_latency_fixed_over_wake")}, indent=1))
    for name in ("wake", "fixed_tick_baseline", "draw_every_display_frame"):
        r = out[name]
        print(
            f"{name}: control {r['control_latency_ms']}, input->capture "
            f"{r['control_input_to_capture_ms'].get('median')}, video {r['video_latency_ms'].get('median')} ms, "
            f"frame {r['frame_ms'].get('median')} ms, rtt {r['ws_rtt_best_ms']} ms"
        )
    print(f"idle page frame {idle.get('median')} ms; wrote {path}")


if __name__ == "__main__":
    main()
