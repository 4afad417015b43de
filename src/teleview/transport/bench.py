"""Latency benchmark of a loopback topology (``teleview stream bench``, benchmarks/bench_transport.py).

Each camera, the cloud (optional) and the display run as their own processes, as with ``stream up``. Per frame
(joined on its capture time) the benchmark collects the stage times the nodes log: encoded (camera node), cloud in
and out, depayloaded, decoded, delivered (RGB image handed to Python) at the display; and per element the records
of GStreamer's latency tracer in every node. Baseline, in the same run: the same encoder and decoder settings in a
single all-C GStreamer pipeline (videotestsrc -> x264enc -> RTP pay -> depay -> avdec_h264 -> fakesink), its
source-to-sink latency from the same tracer: the codec floor that teleview's processes, sockets and Python add to.
"""

from __future__ import annotations

import json
import os
import platform
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from .latency import parse_tracer_log, summarize
from .pipelines import Codec, encoder_desc
from .supervisor import Supervisor
from .topology import load_topology

__all__ = ["BenchConfig", "run_bench", "run_baseline", "plot_cumulative", "STAGES", "StallProbe"]

#: stage order for the cumulative figure (capture is 0 by definition)
STAGES = ["encoded", "cloud_in", "cloud_out", "depayloaded", "decoded", "delivered"]


@dataclass(frozen=True)
class BenchConfig:
    cameras: int = 1
    width: int = 1280
    height: int = 720
    fps: float = 25.0
    seconds: float = 10.0
    cloud: bool = False
    transcode: bool = False
    warmup_s: float = 2.0
    bitrate_kbps: int = 4000
    #: x264enc rate-control buffer of every encoder (None: the Codec default)
    vbv_buf_ms: int | None = None


class StallProbe:
    """How late the machine wakes a sleeping thread, sampled every ``period_s`` while a run goes on: an oracle
    for the load other programs put on it (a late wake-up delays every node's threads alike, and no setting of
    ours can remove it)."""

    def __init__(self, period_s: float = 0.01):
        import threading

        self.period_s = period_s
        self.late_ms: list[float] = []
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="stall-probe", daemon=True)

    def _loop(self) -> None:
        while not self._stop.is_set():
            t = time.monotonic_ns()
            time.sleep(self.period_s)
            self.late_ms.append((time.monotonic_ns() - t) / 1e6 - self.period_s * 1e3)

    def __enter__(self):
        self._thread.start()
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=1)

    def summary(self) -> dict:
        a = np.asarray(self.late_ms)
        if a.size == 0:
            return {"n": 0}
        return {
            "n": int(a.size),
            "late_ms_median": float(np.median(a)),
            "late_ms_p99": float(np.percentile(a, 99)),
            "late_ms_max": float(a.max()),
            "stalls_over_20ms": int((a > 20).sum()),
            "stalled_ms_total": float(a[a > 20].sum()),
        }


def _free_ports(n: int) -> list[int]:
    import socket

    socks = []
    for _ in range(n):
        s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
        s.bind(("127.0.0.1", 0))
        socks.append(s)
    ports = [s.getsockname()[1] for s in socks]
    for s in socks:
        s.close()
    return ports


def bench_topology(cfg: BenchConfig, ports: list[int]) -> str:
    """The TOML topology the benchmark runs."""
    lines = [
        '[hosts.local]\naddress = "127.0.0.1"\n',
        f'[codecs.bench]\nencoder = "x264enc"\nbitrate_kbps = {cfg.bitrate_kbps}\nkeyint_frames = 25\n'
        + (f"vbv_buf_ms = {cfg.vbv_buf_ms}\n" if cfg.vbv_buf_ms is not None else ""),
    ]
    for i in range(cfg.cameras):
        lines.append(
            f'[nodes.cam{i}]\nkind = "camera"\nhost = "local"\n'
            f'source = "pattern:{cfg.width}x{cfg.height}@{cfg.fps:g}"\ncameras = ["c{i}"]\ncodec = "bench"\n'
        )
    if cfg.cloud:
        lines.append('[nodes.cloud]\nkind = "cloud"\nhost = "local"\n')
    lines.append('[nodes.display]\nkind = "display"\nhost = "local"\n')
    p = iter(ports)
    for i in range(cfg.cameras):
        if cfg.cloud:
            lines.append(f'[[streams]]\ncamera = "c{i}"\nfrom = "cam{i}"\nto = "cloud"\nport = {next(p)}\n')
            tc = '\ntranscode = { codec = "bench" }' if cfg.transcode else ""
            lines.append(
                f'[[streams]]\ncamera = "c{i}"\nfrom = "cloud"\nto = "display"\nport = {next(p)}{tc}\n'
            )
        else:
            lines.append(f'[[streams]]\ncamera = "c{i}"\nfrom = "cam{i}"\nto = "display"\nport = {next(p)}\n')
    return "\n".join(lines)


def _read_jsonl(path: Path) -> list[dict]:
    out = []
    if not path.exists():
        return out
    for line in path.read_text().splitlines():
        try:
            out.append(json.loads(line))
        except json.JSONDecodeError:
            pass
    return out


def _q(a) -> dict:
    a = np.asarray(a, np.float64)
    if a.size == 0:
        return {"n": 0, "median": None, "p99": None, "mean": None, "max": None}
    return {
        "n": int(a.size),
        "median": float(np.median(a)),
        "p99": float(np.percentile(a, 99)),
        "mean": float(a.mean()),
        "max": float(a.max()),
    }


def run_bench(
    cfg: BenchConfig, workdir: str | Path | None = None, progress=None, env: dict[str, str] | None = None
) -> dict:
    """Run the topology for warm-up + ``seconds`` and return the result dictionary (see module docstring).

    ``env``: environment additions for every node process (``PYTHONPATH`` of another revision's ``src`` runs
    that revision's nodes: the benchmark's ``--before``)."""
    tmp = Path(workdir or tempfile.mkdtemp(prefix="teleview-bench-"))
    tmp.mkdir(parents=True, exist_ok=True)
    ports = _free_ports(2 * cfg.cameras)
    topo_path = tmp / "bench.toml"
    topo_path.write_text(bench_topology(cfg, ports))
    topo = load_topology(topo_path)
    logs = tmp / "logs"
    extra = {n: ["--stages", "--tracer-log", str(logs / f"{n}.tracer")] for n in topo.nodes}
    logs.mkdir(exist_ok=True)
    load_before = os.getloadavg()
    sup = Supervisor(
        topo,
        list(topo.nodes),
        log_dir=logs,
        restart=False,
        extra_args=extra,
        extra_env={n: dict(env or {}) for n in topo.nodes},
    )
    probe = StallProbe()
    sup.start()
    try:
        # processes start slowly on a busy machine: the clock starts when every camera reaches the display
        want = {f"c{i}" for i in range(cfg.cameras)}
        t_wait = time.monotonic() + 90
        while time.monotonic() < t_wait:
            seen = {r["camera"] for r in _read_jsonl(logs / "display.jsonl") if r.get("event") == "frame"}
            if want <= seen:
                break
            time.sleep(0.25)
        t_start = time.time_ns()
        t_end = time.monotonic() + cfg.warmup_s + cfg.seconds
        with probe:
            while time.monotonic() < t_end:
                if progress:
                    progress()
                time.sleep(0.25)
        for n in topo.nodes:  # stop the cameras first and let the last frames arrive
            if topo.nodes[n].kind == "camera":
                sup.procs[n].terminate()
        for n in topo.nodes:
            if topo.nodes[n].kind == "camera":
                try:
                    sup.procs[n].wait(15)
                except subprocess.TimeoutExpired:
                    sup.procs[n].kill()
        time.sleep(1.0)
    finally:
        sup.stop()
    load_after = os.getloadavg()
    t_measure = t_start + int(cfg.warmup_s * 1e9)

    # -- per-frame stage times, joined on (camera, capture_ns)
    stage_t: dict[tuple[str, int], dict[str, int]] = defaultdict(dict)
    dropped_at_encoder, errors = 0, []
    for n in topo.nodes:
        last_cam = {"dropped": {}, "errors": [f"{n}: no stats logged"]}
        for rec in _read_jsonl(logs / f"{n}.jsonl"):
            if rec["event"] == "stage":
                stage_t[(rec["camera"], rec["capture_ns"])].setdefault(rec["stage"], rec["t_ns"])
            elif rec["event"] == "stats" and topo.nodes[n].kind == "camera":
                last_cam = rec["stats"]
        if topo.nodes[n].kind == "camera":
            dropped_at_encoder += sum(last_cam["dropped"].values())
            errors += last_cam["errors"]
    # frames sent = frames that left an encoder (a frame dropped before the encoder is counted apart)
    frames_sent = sum(1 for v in stage_t.values() if "encoded" in v)
    disp = _read_jsonl(logs / "display.jsonl")
    received = [r for r in disp if r["event"] == "frame"]
    disp_stats = [r for r in disp if r["event"] == "stats"]
    measured = [r for r in received if r["capture_ns"] >= t_measure]
    stages = []
    keys = [(r["camera"], r["capture_ns"]) for r in measured]
    for st in ["capture"] + STAGES:
        if st == "capture":
            cum = [0.0] * len(keys)
        else:
            cum = [(stage_t[k][st] - k[1]) / 1e6 for k in keys if st in stage_t[k]]
        if cum:
            q = _q(cum)
            stages.append(
                {
                    "stage": st,
                    "cumulative_ms_median": q["median"],
                    "cumulative_ms_p99": q["p99"],
                    "cumulative_ms_mean": q["mean"],
                    "n": q["n"],
                    "frames_ms": [round(x, 3) for x in cum],
                }
            )
    for a, b in zip(stages, stages[1:], strict=False):
        b["component_ms_median"] = b["cumulative_ms_median"] - a["cumulative_ms_median"]
    tracer = []
    for n in topo.nodes:
        tl = logs / f"{n}.tracer"
        if tl.exists():
            recs, _bad = parse_tracer_log(tl)
            tracer += summarize(recs, prefix=f"{n}/", skip=int(cfg.warmup_s * cfg.fps))
    decoded = [(stage_t[k]["decoded"] - k[1]) / 1e6 for k in keys if "decoded" in stage_t[k]]
    last_stats = disp_stats[-1]["stats"] if disp_stats else {}
    # where the frames that left an encoder but never reached Python went (first and last ones matter: start-up
    # and shutdown; the rest are counted by the display as receiver or consumer drops)
    got = {(r["camera"], r["capture_ns"]) for r in received}
    enc_caps = sorted(k[1] for k, v in stage_t.items() if "encoded" in v)
    lost = sorted(k for k, v in stage_t.items() if "encoded" in v and k not in got)
    lost_where = [
        {
            "camera": c,
            "s_after_first_frame": round((cap - enc_caps[0]) / 1e9, 3),
            "s_before_last_frame": round((enc_caps[-1] - cap) / 1e9, 3),
            "stages_reached": sorted(stage_t[(c, cap)]),
        }
        for c, cap in lost[:50]
    ]
    return {
        "config": asdict(cfg),
        "machine": machine_info(load_before, load_after),
        "frames_sent": frames_sent,
        "frames_received": len(received),
        "frames_dropped_at_encoder": dropped_at_encoder,
        "lost_packets": sum(s.get("lost_packets", 0) for s in last_stats.values()),
        "measured_frames": len(measured),
        "end_to_end_ms": _q([r["latency_ms"] for r in measured]),  # capture -> RGB frame delivered to Python
        "capture_to_decoded_ms": _q(decoded),
        "stages": stages,
        "tracer_elements": tracer,
        "errors": errors,
        "display_stats": last_stats,
        "frames_lost": len(lost),
        "frames_lost_where": lost_where,
        "machine_stalls": probe.summary(),
    }


def run_baseline(width: int, height: int, fps: float, seconds: float, codec: Codec = Codec()) -> dict:
    """The all-C codec floor: one gst-launch pipeline with teleview's encoder and decoder settings, no network."""
    with tempfile.TemporaryDirectory() as d:
        log = Path(d) / "baseline.tracer"
        n = int(seconds * fps)
        num = int(round(fps))
        desc = (
            f"videotestsrc is-live=true num-buffers={n} pattern=ball ! video/x-raw,width={width},height={height},"
            f"framerate={num}/1 ! {encoder_desc(codec)} ! rtph264pay pt=96 config-interval=-1 "
            "aggregate-mode=zero-latency mtu=1200 ! rtph264depay ! h264parse ! avdec_h264 thread-type=slice "
            "max-threads=2 ! videoconvert ! video/x-raw,format=RGB ! fakesink sync=false"
        )
        env = dict(
            os.environ,
            GST_TRACERS="latency(flags=pipeline+element)",
            GST_DEBUG="GST_TRACER:7",
            GST_DEBUG_FILE=str(log),
            GST_DEBUG_NO_COLOR="1",
        )
        subprocess.run(
            ["gst-launch-1.0", "-q", *_split(desc)],
            env=env,
            check=True,
            timeout=seconds + 60,
            stdout=subprocess.DEVNULL,
        )
        recs, _ = parse_tracer_log(log)
    skip = int(2 * fps)
    e2e = [r.time_ns / 1e6 for r in recs if r.kind == "pipeline"][skip:]
    return {"pipeline": desc, "source_to_sink_ms": _q(e2e), "elements": summarize(recs, skip=skip)}


def _split(desc: str) -> list[str]:
    import shlex

    return shlex.split(desc)


def machine_info(load_before=None, load_after=None) -> dict:
    info = {
        "platform": platform.platform(),
        "machine": platform.machine(),
        "cpu_count": os.cpu_count(),
        "python": sys.version.split()[0],
    }
    try:
        from .gst import init

        info["gstreamer"] = init().version_string()
    except Exception:  # noqa: BLE001 - info only
        pass
    info["numpy"] = np.__version__
    if load_before is not None:
        info["loadavg_1_5_15_before"] = list(load_before)
        info["loadavg_1_5_15_after"] = list(load_after)
    try:
        info["git_commit"] = subprocess.run(
            ["git", "rev-parse", "HEAD"], capture_output=True, text=True, check=True
        ).stdout.strip()
    except Exception:  # noqa: BLE001
        info["git_commit"] = None
    return info


def plot_cumulative(results: dict | list[dict], path: str | Path, budget_ms: float = 40.0) -> None:
    """The thesis-style figure: cumulative latency per stage, mean as a line, each frame as a dot."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    runs = results if isinstance(results, list) else [results]
    fig, axes = plt.subplots(1, len(runs), figsize=(5.5 * len(runs), 4.2), squeeze=False)
    rng = np.random.default_rng(0)
    for ax, res in zip(axes[0], runs, strict=True):
        st = res["stages"]
        for i, s in enumerate(st):
            y = np.asarray(s["frames_ms"])
            ax.scatter(i + rng.uniform(-0.12, 0.12, y.size), y, s=4, alpha=0.35, color="tab:blue", lw=0)
        ax.plot(range(len(st)), [s["cumulative_ms_mean"] for s in st], "-o", color="tab:red", label="mean")
        ax.axhline(budget_ms, ls="--", color="gray", lw=1, label=f"{budget_ms:g} ms budget")
        ax.set_xticks(range(len(st)), [s["stage"] for s in st], rotation=30, ha="right")
        c = res["config"]
        ax.set_title(
            f"{c['cameras']} x {c['width']}x{c['height']}@{c['fps']:g}"
            + (" via cloud" + (" (transcode)" if c["transcode"] else "") if c["cloud"] else "")
        )
        ax.set_ylabel("cumulative latency since capture (ms)")
        ax.set_ylim(0, max(budget_ms * 1.5, min(200, max(max(s["frames_ms"] or [0]) for s in st) * 1.05)))
        ax.legend(loc="upper left", fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def encoder_frame_costs(
    width: int = 1280,
    height: int = 720,
    vbv_ms: tuple[int, ...] = (80, 600),
    frames: int = 100,
    repeats: int = 3,
    codec: Codec = Codec(),
) -> dict:
    """x264enc alone, one frame at a time (push, wait for its output): encode time and size of keyframes and
    P-frames per rate-control buffer ``vbv_ms``, on the benchmark's own pattern and on it with sensor-like noise
    (Gaussian, sigma 4 levels), settings alternated ``repeats`` times. Medians over repeats of per-run medians."""
    from dataclasses import replace

    import cv2

    from .gst import init
    from .pattern import PatternSource

    Gst = init()
    src = PatternSource(["c"], width, height, 1000.0)
    rng = np.random.default_rng(0)
    contents: dict[str, list[bytes]] = {"pattern": [], "pattern_noise4": []}
    for _ in range(frames):
        img = src.read().image
        noisy = np.clip(img + rng.normal(0, 4, img.shape), 0, 255).astype(np.uint8)
        for name, im in (("pattern", img), ("pattern_noise4", noisy)):
            contents[name].append(cv2.cvtColor(im, cv2.COLOR_RGB2YUV_I420).tobytes())

    def one(data: list[bytes], vbv: int):
        enc = encoder_desc(replace(codec, vbv_buf_ms=vbv)).split("! ", 2)[2]  # from x264enc on (I420 in)
        desc = (
            f"appsrc name=a is-live=true format=time caps=video/x-raw,format=I420,width={width},height={height},"
            f"framerate=25/1,colorimetry=bt601 ! {enc} ! appsink name=s sync=false"
        )
        p = Gst.parse_launch(desc)
        a, s = p.get_by_name("a"), p.get_by_name("s")
        p.set_state(Gst.State.PLAYING)
        rows = []
        for i, fr in enumerate(data):
            b = Gst.Buffer.new_wrapped(fr)
            b.pts, b.duration = i * 40_000_000, 40_000_000
            t = time.perf_counter()
            a.emit("push-buffer", b)
            out = s.emit("pull-sample").get_buffer()
            rows.append(
                (
                    (time.perf_counter() - t) * 1e3,
                    out.get_size(),
                    not out.has_flags(Gst.BufferFlags.DELTA_UNIT),
                )
            )
        p.set_state(Gst.State.NULL)
        ms, size, key = (np.array(c) for c in zip(*rows[5:], strict=True))
        return [np.median(ms[key]), np.median(ms[~key]), np.median(size[key]), np.median(size[~key])]

    runs: dict[tuple[str, int], list] = {(c, v): [] for c in contents for v in vbv_ms}
    for _ in range(repeats):
        for c, v in runs:
            runs[(c, v)].append(one(contents[c], v))
    out = {}
    for (c, v), rs in runs.items():
        m = np.median(np.array(rs), axis=0)
        out[f"{c}_vbv{v}"] = {
            "keyframe_encode_ms": float(m[0]),
            "pframe_encode_ms": float(m[1]),
            "keyframe_bytes": int(m[2]),
            "pframe_bytes": int(m[3]),
        }
    return {"width": width, "height": height, "bitrate_kbps": codec.bitrate_kbps, "results": out}
