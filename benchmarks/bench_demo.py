"""What the operator sees: `teleview demo` started as the README starts it (its own process, default arguments),
Debian's Chromium on the same machine opening the console, every figure read from the page itself.

Per scenario, after a warm-up: each tile's presented frame rate and capture->glass latency (the page's own
measurement: wall time at the animation frame that presents a decoded frame, minus its capture time), the trend of
latency over the run (slope, ms per s), the page's flow-control state (degraded, frames skipped), per-process CPU
(the demo, its simulated site, the browser), the demo's RSS, and the live stage times from the console's
``/api/stats``. In the same run, the view pipeline alone on the same simulated frames (the isolated figure), so the
live stage times are compared with it as a ratio.

Scenarios: ``normal`` (loopback), ``cpu4x`` (the page's CPU throttled 4x through the DevTools protocol),
``link4mbit`` (demo and browser in two network namespaces joined by a veth pair shaped to 4 Mbit/s with tc; needs
root).

    python benchmarks/bench_demo.py                                   # all three, 60 s each -> results/demo_live.json
    python benchmarks/bench_demo.py --scenarios normal --duration 600 --soak   # the 10-minute soak -> demo_soak.json
"""

from __future__ import annotations

import argparse
import json
import os
import re
import socket
import statistics
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np
import psutil

HERE = Path(__file__).resolve().parent
REPO = HERE.parent
sys.path.insert(0, str(HERE))
sys.path.insert(0, str(REPO / "tests"))

from common import RESULTS, environment, write  # noqa: E402

TELEVIEW = REPO / ".venv" / "bin" / "teleview"
CAMERAS = ("cam_a", "cam_b")
VIEWS = ("augmented", "novel_behind", "novel_between", "depth")
TARGETS = {
    "camera_fps_min": 24.0,
    "camera_latency_ms_median_max": 80.0,
    "view_fps_min": 15.0,
    "view_fps_moonshot": 25.0,
    "view_latency_ms_median_max": 150.0,
    "view_latency_ms_p95_max": 250.0,
    "slow_client_latency_ms_median_max": 300.0,
    "slow_client_slope_ms_per_s_max": 1.0,
    "soak_rss_growth_mb_max": 50.0,
    "live_over_isolated_stage_ratio_max": 1.5,
}


def _free_tcp_port(preferred: int = 8080) -> int:
    with socket.socket() as s:
        try:
            s.bind(("127.0.0.1", preferred))
            return preferred
        except OSError:
            s.bind(("127.0.0.1", 0))
            return s.getsockname()[1]


class Demo:
    """``teleview demo`` in its own process (optionally inside a network namespace), until closed."""

    def __init__(self, args: list[str], netns: str | None = None):
        argv = [str(TELEVIEW), "demo", *args]
        if netns:
            argv = ["ip", "netns", "exec", netns, *argv]
        self.t0 = time.monotonic()
        self.proc = subprocess.Popen(
            argv, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, cwd=REPO, env=os.environ.copy()
        )
        self.url = None
        self.lines: list[str] = []
        for line in self.proc.stdout:
            self.lines.append(line.rstrip())
            m = re.search(r"teleview console at (http://\S+)", line)
            if m:
                self.url = m.group(1)
                break
        self.startup_s = time.monotonic() - self.t0
        if self.url is None:
            raise RuntimeError("teleview demo did not start:\n" + "\n".join(self.lines[-20:]))
        threading.Thread(target=lambda: [None for _ in self.proc.stdout], daemon=True).start()
        self.ps = psutil.Process(self.proc.pid)

    def processes(self) -> dict[str, list[psutil.Process]]:
        """'demo': the console process; 'site': its simulated site (a child)."""
        try:
            kids = self.ps.children(recursive=True)
        except psutil.Error:
            kids = []
        site = [p for p in kids if " node site " in _cmd(p) + " "]
        return {"demo": [self.ps, *(p for p in kids if p not in site)], "site": site}

    def close(self) -> None:
        for p in [*self.ps.children(recursive=True), self.ps]:
            try:
                p.terminate()
            except psutil.Error:
                pass
        try:
            self.proc.wait(timeout=20)
        except subprocess.TimeoutExpired:
            self.proc.kill()


def _cmd(p: psutil.Process) -> str:
    try:
        return " ".join(p.cmdline())
    except psutil.Error:
        return ""


def _browser_processes(since: float) -> list[psutil.Process]:
    out = []
    for p in psutil.process_iter(["name", "create_time"]):
        try:
            if "chrom" in (p.info["name"] or "") and p.info["create_time"] >= since - 1:
                out.append(p)
        except psutil.Error:
            pass
    return out


def _cpu_s(procs: list[psutil.Process]) -> float:
    total = 0.0
    for p in procs:
        try:
            t = p.cpu_times()
            total += t.user + t.system
        except psutil.Error:
            pass
    return total


def _rss_mb(procs: list[psutil.Process]) -> float:
    total = 0
    for p in procs:
        try:
            total += p.memory_info().rss
        except psutil.Error:
            pass
    return total / 2**20


def _stats(page) -> dict:
    """The console's /api/stats, fetched by the page itself (its origin and token cookie; no proxy in between)."""
    return page.evaluate("fetch('/api/stats', {cache: 'no-store'}).then((r) => r.json())")


def _summarise(log: dict[str, list], duration_s: float) -> dict:
    """Per stream: frames, fps, latency median/p95 and its slope over the run (least squares, ms per s)."""
    out = {}
    for name, rows in log.items():
        if not rows:
            out[name] = {
                "frames": 0,
                "fps": 0.0,
                "latency_ms_median": None,
                "latency_ms_p95": None,
                "slope_ms_per_s": None,
            }
            continue
        a = np.asarray(rows, float)
        t = (a[:, 0] - a[0, 0]) / 1e3
        lat = a[:, 1]
        slope = float(np.polyfit(t, lat, 1)[0]) if len(a) > 10 and t[-1] > 1 else None
        out[name] = {
            "frames": len(a),
            "fps": len(a) / duration_s,
            "latency_ms_median": float(np.median(lat)),
            "latency_ms_p95": float(np.percentile(lat, 95)),
            "slope_ms_per_s": slope,
        }
    return out


def run_scenario(name: str, duration_s: float, warmup_s: float, soak: bool = False) -> dict:
    if name == "normal_no_scan_thread":  # the baseline: each view waits for its scan's work
        result = _run_scenario("normal", duration_s, warmup_s, soak, ["--no-scan-thread"], shot_name=name)
        result["scenario"] = name
        return result
    return _run_scenario(name, duration_s, warmup_s, soak)


def _run_scenario(
    name: str,
    duration_s: float,
    warmup_s: float,
    soak: bool = False,
    extra_args: tuple = (),
    shot_name: str | None = None,
) -> dict:
    from console_harness import CHROMIUM, CHROMIUM_ARGS
    from playwright.sync_api import sync_playwright

    lab = None
    netns = None
    executable = CHROMIUM
    demo_args: list[str] = list(extra_args)
    tmp = tempfile.TemporaryDirectory(prefix="tv-bench-")
    if name == "link4mbit":
        from netns import Lab

        lab = Lab()
        srv, cli = lab.add("srv"), lab.add("cli")
        srv_ip, cli_ip = lab.link(srv, cli)
        veth = (
            subprocess.run(
                ["ip", "-n", srv, "-o", "link", "show", "type", "veth"],
                capture_output=True,
                text=True,
                check=True,
            )
            .stdout.split(":")[1]
            .strip()
            .split("@")[0]
        )
        # the server's side of the link (server -> browser) shaped to 4 Mbit/s, with a queue of 100 ms
        subprocess.run(
            [
                "ip",
                "netns",
                "exec",
                srv,
                "tc",
                "qdisc",
                "add",
                "dev",
                veth,
                "root",
                "tbf",
                "rate",
                "4mbit",
                "burst",
                "32kbit",
                "latency",
                "100ms",
            ],
            check=True,
        )
        netns = srv
        demo_args += ["--host", srv_ip, "--port", "8080", "--token", "bench-" + os.urandom(6).hex()]
        wrapper = Path(tmp.name) / "chromium-in-netns"
        wrapper.write_text(f'#!/bin/sh\nexec ip netns exec {cli} {CHROMIUM} "$@"\n')
        wrapper.chmod(0o755)
        executable = str(wrapper)
    else:
        port = _free_tcp_port(8080)
        if port != 8080:
            demo_args += ["--port", str(port)]
    t_start = time.time()
    demo = Demo(demo_args, netns=netns)
    extra_args = []
    if (
        netns
    ):  # WebCodecs needs a secure context: plain http to a non-loopback address is one only when told so
        extra_args = [f"--unsafely-treat-insecure-origin-as-secure={demo.url.split('/?')[0]}"]
    print(f"[{name}] demo up in {demo.startup_s:.1f} s at {demo.url}", flush=True)
    samples = []
    try:
        with sync_playwright() as pw:
            ctx = pw.chromium.launch_persistent_context(
                str(Path(tmp.name) / "profile"),
                executable_path=executable,
                headless=True,
                args=[*CHROMIUM_ARGS, *extra_args],
                viewport={"width": 1600, "height": 900},
            )
            page = ctx.new_page()
            page.goto(demo.url)
            try:
                page.wait_for_selector(".tile canvas", timeout=60_000)
            except Exception as exc:
                status = page.evaluate(
                    "document.getElementById('status') && document.getElementById('status').textContent"
                )
                raise RuntimeError(f"no tile on the page within 60 s (page status: {status!r})") from exc
            if name == "cpu4x":
                cdp = ctx.new_cdp_session(page)
                cdp.send("Emulation.setCPUThrottlingRate", {"rate": 4})
            time.sleep(warmup_s)
            page.evaluate("window.teleview.drain()")
            browser = _browser_processes(t_start)
            procs = demo.processes()
            cpu0 = {"demo": _cpu_s(procs["demo"]), "site": _cpu_s(procs["site"]), "browser": _cpu_s(browser)}
            rss0 = _rss_mb(procs["demo"]) + _rss_mb(procs["site"])
            log: dict[str, list] = {}
            t0 = time.monotonic()
            next_stats = t0
            degraded_seen = 0
            while time.monotonic() - t0 < duration_s:
                time.sleep(1.0)
                for k, v in page.evaluate("window.teleview.drain()").items():
                    log.setdefault(k, []).extend(v)
                if page.evaluate("window.teleview.flow() && window.teleview.flow().degraded"):
                    degraded_seen += 1
                if time.monotonic() >= next_stats:
                    next_stats += 5.0 if not soak else 30.0
                    snap = _stats(page)
                    procs = demo.processes()
                    samples.append(
                        {
                            "t_s": round(time.monotonic() - t0, 1),
                            "rss_mb": _rss_mb(procs["demo"]) + _rss_mb(procs["site"]),
                            "stages_ms": snap["stages_ms"],
                            "server_streams": {s["name"]: s for s in snap["streams"]},
                            "pages": snap.get("pages"),
                        }
                    )
                    lat = {
                        k: round(float(np.median([r[1] for r in v[-50:]])), 1) for k, v in log.items() if v
                    }
                    print(f"[{name}] t={samples[-1]['t_s']:5.0f}s latency {lat}", flush=True)
            wall = time.monotonic() - t0
            procs = demo.processes()
            browser = _browser_processes(t_start)
            cpu = {
                "demo": _cpu_s(procs["demo"]) - cpu0["demo"],
                "site": _cpu_s(procs["site"]) - cpu0["site"],
                "browser": _cpu_s(browser) - cpu0["browser"],
            }
            rss1 = _rss_mb(procs["demo"]) + _rss_mb(procs["site"])
            shot = RESULTS / f"demo_{shot_name or name}.png"
            page.screenshot(path=str(shot))
            flow = page.evaluate("window.teleview.flow()")
            ctx.close()
    finally:
        demo.close()
        if lab is not None:
            lab.close()
        tmp.cleanup()
    streams = _summarise(log, wall)
    stage_names = sorted({k for s in samples for k in s["stages_ms"]})
    live_stages = {
        k: statistics.median([s["stages_ms"][k] for s in samples if k in s["stages_ms"]]) for k in stage_names
    }
    return {
        "scenario": name,
        "duration_s": wall,
        "startup_s": demo.startup_s,
        "streams": streams,
        "cpu_percent_of_one_core": {k: 100 * v / wall for k, v in cpu.items()},
        "rss_mb_start": rss0,
        "rss_mb_end": rss1,
        "rss_growth_mb": rss1 - rss0,
        "live_stage_ms_median": live_stages,
        "degraded_seconds": degraded_seen,
        "page_flow_at_end": flow,
        "samples": samples,
        "latency_log": {
            k: [[round(r[0] - log[k][0][0], 1), round(r[1], 1)] for r in v] for k, v in log.items() if v
        },
        "screenshot": str(shot.relative_to(REPO)),
    }


_ISOLATED = r"""
import json, sys, time, numpy as np
from teleview.sim import MineDrift, SimConfig
from teleview.views import ViewPipeline, PipelineConfig, tune_allocator
tune_allocator()
n = int(sys.argv[1])
drift = MineDrift(SimConfig(seed=0))
inputs, nxt = [], 0
for seq in range(n):
    fr = {c: drift.camera_frame(c, seq) for c in drift.rig.cameras}
    scan, t = None, max(f.capture_ns for f in fr.values())
    while drift.scan_time_ns(nxt + 1) <= t:
        nxt += 1
        scan = drift.lidar_scan(nxt - 1)
    inputs.append((fr, scan))
pipe = ViewPipeline(drift.rig, PipelineConfig())
rows = [pipe.process(fr, scan).stage_ms for fr, scan in inputs]
print(json.dumps({k: float(np.median([r[k] for r in rows])) for k in rows[0]}))
"""


def isolated_pipeline(frames: int = 60) -> dict:
    """The console's view pipeline (default config) alone, in a fresh process, on the demo's simulated frames:
    median ms per stage (the console reports ``<stage>_ms`` medians over its last 100 frames)."""
    out = subprocess.run(
        [str(REPO / ".venv" / "bin" / "python"), "-c", _ISOLATED, str(frames)],
        capture_output=True,
        text=True,
        check=True,
        cwd=REPO,
    )
    return {f"{k}_ms": v for k, v in json.loads(out.stdout.strip().splitlines()[-1]).items()}


def _plot(result: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scen = result["scenarios"]
    fig, axes = plt.subplots(len(scen), 1, figsize=(10, 2.8 * len(scen)), squeeze=False, sharex=True)
    for ax, s in zip(axes[:, 0], scen, strict=True):
        for name, rows in s["latency_log"].items():
            a = np.asarray(rows, float)
            if len(a):
                ax.plot(a[:, 0] / 1e3, a[:, 1], ".", ms=1.5, label=name)
        ax.set_ylabel("capture→glass ms")
        ax.set_title(f"{s['scenario']}: per presented frame")
        ax.set_yscale("log")
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7, markerscale=6, ncol=3)
    axes[-1, 0].set_xlabel("s since the measurement started")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def _verdicts(result: dict) -> dict:
    t = TARGETS
    v = {}
    for s in result["scenarios"]:
        st = s["streams"]
        if s["scenario"] == "normal":
            v["cameras_fps"] = all(st.get(c, {}).get("fps", 0) >= t["camera_fps_min"] for c in CAMERAS)
            v["cameras_latency"] = all(
                (st.get(c, {}).get("latency_ms_median") or 1e9) <= t["camera_latency_ms_median_max"]
                for c in CAMERAS
            )
            v["views_fps"] = all(st.get(x, {}).get("fps", 0) >= t["view_fps_min"] for x in VIEWS)
            v["views_latency_median"] = all(
                (st.get(x, {}).get("latency_ms_median") or 1e9) <= t["view_latency_ms_median_max"]
                for x in VIEWS
            )
            v["views_latency_p95"] = all(
                (st.get(x, {}).get("latency_ms_p95") or 1e9) <= t["view_latency_ms_p95_max"] for x in VIEWS
            )
            iso = result["isolated_stage_ms_median"].get("total_ms")
            live = s["live_stage_ms_median"].get("total_ms")
            if iso and live:
                result["live_over_isolated_total"] = live / iso
                v["stage_ratio"] = live / iso <= t["live_over_isolated_stage_ratio_max"]
        else:
            ok_med = all(
                (st.get(x, {}).get("latency_ms_median") or 1e9) <= t["slow_client_latency_ms_median_max"]
                for x in (*CAMERAS, *VIEWS)
                if st.get(x, {}).get("frames")
            )
            ok_slope = all(
                (st.get(x, {}).get("slope_ms_per_s") or 0) < t["slow_client_slope_ms_per_s_max"]
                for x in (*CAMERAS, *VIEWS)
                if st.get(x, {}).get("frames")
            )
            v[f"{s['scenario']}_latency_median"] = ok_med
            v[f"{s['scenario']}_not_growing"] = ok_slope
            v[f"{s['scenario']}_page_shows_degraded"] = s["degraded_seconds"] > 0
        if result.get("soak"):
            v["soak_rss"] = s["rss_growth_mb"] < t["soak_rss_growth_mb_max"]
    return v


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument(
        "--scenarios",
        default="normal,normal_no_scan_thread,cpu4x,link4mbit",
        help="comma-separated: normal, normal_no_scan_thread (the baseline: no scan thread), cpu4x, link4mbit",
    )
    ap.add_argument(
        "--duration", type=float, default=60.0, help="seconds measured per scenario, after the warm-up"
    )
    ap.add_argument(
        "--warmup", type=float, default=15.0, help="seconds between the page's first tile and measuring"
    )
    ap.add_argument("--soak", action="store_true", help="write demo_soak.json (RSS growth and latency trend)")
    ap.add_argument("--isolated-frames", type=int, default=60, help="frames of the isolated pipeline run")
    args = ap.parse_args()
    scenarios = [s.strip() for s in args.scenarios.split(",") if s.strip()]
    result = {"benchmark": "demo", "what": __doc__.split("\n\n")[0], "targets": TARGETS, "soak": args.soak}
    result["scenarios"], result["failed_scenarios"] = [], {}
    for s in scenarios:
        try:
            result["scenarios"].append(run_scenario(s, args.duration, args.warmup, args.soak))
        except Exception as exc:  # noqa: BLE001 - a scenario that cannot run is reported, the others still run
            print(f"[{s}] failed: {type(exc).__name__}: {exc}", flush=True)
            result["failed_scenarios"][s] = f"{type(exc).__name__}: {str(exc)[:500]}"
    print("isolated pipeline ...", flush=True)
    result["isolated_stage_ms_median"] = isolated_pipeline(args.isolated_frames)
    result["verdicts"] = _verdicts(result)
    result.update(environment(("numpy", "numba", "aiohttp", "playwright")))
    name = "demo_soak" if args.soak else "demo_live"
    _plot(result, RESULTS / f"{name}.png")
    path = write(name, result)
    for s in result["scenarios"]:
        print(
            f"== {s['scenario']} ({s['duration_s']:.0f} s, CPU % of one core {s['cpu_percent_of_one_core']})"
        )
        for k, v in s["streams"].items():
            print(
                f"   {k:14s} {v['fps']:5.1f} fps  median {v['latency_ms_median'] or 0:6.0f} ms  p95 {v['latency_ms_p95'] or 0:6.0f} ms  slope {v['slope_ms_per_s'] or 0:+.2f} ms/s"
            )
        print(f"   live stages {s['live_stage_ms_median']}")
    print(f"isolated stages {result['isolated_stage_ms_median']}")
    print(f"verdicts {result['verdicts']}\nwrote {path}")


if __name__ == "__main__":
    main()
