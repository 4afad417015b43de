"""Console latency and soak: the simulated rig served by the real console to Debian's Chromium on loopback.

Capture-to-presented latency is measured in the page (decoded frame drawn, at the animation frame that presents it,
against the frame's capture time on the server's clock, ping/pong offset-corrected). The server's RSS and the
page's latency are sampled over the run: the soak passes when RSS grows < 50 MB and latency does not grow.

    python benchmarks/bench_console.py --duration 60          # latency at 1280x720 -> results/console_latency.json
    python benchmarks/bench_console.py --duration 600 --soak  # the 10-minute soak -> results/console_soak.json
"""

from __future__ import annotations

import argparse
import statistics
import sys
import time
from pathlib import Path

import psutil

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parent.parent / "tests"))

from common import environment, write  # noqa: E402
from console_harness import RunningConsole, browser_page  # noqa: E402

from teleview.sim import SimConfig, SimSource  # noqa: E402

GOAL_MS = 100.0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--duration", type=float, default=60.0, help="seconds of measurement after warm-up")
    ap.add_argument("--width", type=int, default=1280)
    ap.add_argument("--height", type=int, default=720)
    ap.add_argument("--soak", action="store_true", help="write console_soak.json (RSS and latency trend)")
    ap.add_argument("--cameras-only", action="store_true", help="no view pipeline: camera streams alone")
    ap.add_argument(
        "--browser",
        choices=("chromium", "firefox"),
        default="chromium",
        help="Debian's Chromium through Playwright, or Firefox ESR over WebDriver BiDi (tests/firefox_harness.py)",
    )
    args = ap.parse_args()
    if args.browser == "firefox":
        from firefox_harness import firefox_page

        open_page = firefox_page
    else:
        open_page = browser_page

    cfg = SimConfig(seed=0)
    if (args.width, args.height) != (1280, 720):
        cfg = cfg.with_camera_size(args.width, args.height)
    src = SimSource(cfg, realtime=True)
    producer = None
    if args.cameras_only:
        from teleview.console.producers import LidarOverlayProducer

        producer = LidarOverlayProducer(src.rig)
        producer.streams, producer.augmentations = {}, {}
    proc = psutil.Process()
    samples = []
    with RunningConsole(src, producer=producer) as c, open_page() as page:
        page.goto(c.url)
        page.wait_for_selector(".tile canvas", timeout=60_000)
        time.sleep(10)  # warm-up: JIT caches, encoders, decoder start
        rss0 = proc.memory_info().rss
        t0 = time.monotonic()
        while time.monotonic() - t0 < args.duration:
            time.sleep(min(10.0, max(1.0, args.duration / 30)))
            summary = page.evaluate("window.teleview.summary()")
            snap = c.server.snapshot()
            samples.append(
                {
                    "t_s": round(time.monotonic() - t0, 1),
                    "rss_mb": proc.memory_info().rss / 2**20,
                    "page": summary,
                    "server_streams": snap["streams"],
                    "stages_ms": snap["stages_ms"],
                }
            )
            cam = summary.get("cam_a", {})
            print(
                f"t={samples[-1]['t_s']:6.1f}s rss={samples[-1]['rss_mb']:.0f}MB cam_a latency={cam.get('latency_ms')} "
                f"fps={cam.get('fps', 0):.1f}",
                flush=True,
            )
        shot = "console_bench.png" if args.browser == "chromium" else f"console_bench_{args.browser}.png"
        page.screenshot(path=str(Path(__file__).resolve().parent / "results" / shot))
    lat = [
        s["page"]["cam_a"]["latency_ms"]
        for s in samples
        if s["page"].get("cam_a", {}).get("latency_ms") is not None
    ]
    fps = [s["page"]["cam_a"]["fps"] for s in samples if "cam_a" in s["page"]]
    half = max(1, len(lat) // 2)
    result = {
        "benchmark": "console",
        "resolution": [args.width, args.height],
        "cameras_only": args.cameras_only,
        "browser": args.browser,
        "duration_s": args.duration,
        "cam_a_latency_ms_median": statistics.median(lat) if lat else None,
        "cam_a_latency_ms_first_half_median": statistics.median(lat[:half]) if lat else None,
        "cam_a_latency_ms_second_half_median": statistics.median(lat[half:]) if len(lat) > 1 else None,
        "cam_a_fps_median": statistics.median(fps) if fps else None,
        "goal_latency_ms": GOAL_MS,
        "rss_growth_mb": samples[-1]["rss_mb"] - rss0 / 2**20 if samples else None,
        "rss_goal_mb": 50.0,
        "sim_skipped": dict(src.skipped),
        "samples": samples,
        **environment(("numpy", "numba", "aiohttp", "playwright")),
    }
    name = "console_soak" if args.soak else "console_latency" + ("_cameras_only" if args.cameras_only else "")
    if args.browser != "chromium":
        name += f"_{args.browser}"
    path = write(name, result)
    print(
        f"median capture->presented latency {result['cam_a_latency_ms_median']} ms (goal <= {GOAL_MS}); "
        f"RSS growth {result['rss_growth_mb']:.1f} MB; wrote {path}"
    )


if __name__ == "__main__":
    main()
