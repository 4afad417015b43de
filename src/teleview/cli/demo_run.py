"""The demo's two modes, kept apart from argument parsing."""

from __future__ import annotations

import json
import platform
import time
from collections import defaultdict
from pathlib import Path

import cv2
import numpy as np

from teleview.sensors import Frame, Scan


def _drift(seed: int, width: int, height: int):
    from teleview.sim import MineDrift, SimConfig

    cfg = SimConfig(seed=seed)
    if (width, height) != (cfg.cameras[0].width, cfg.cameras[0].height):
        cfg = cfg.with_camera_size(width, height)
    return MineDrift(cfg)


def run_headless(out: Path, frames: int, seed: int = 0, width: int = 1280, height: int = 720) -> dict:
    """Write ``frames`` frames per camera with the latest lidar scan drawn in, and summary.json. Returns the summary."""
    from rich.progress import Progress

    from teleview.sim import SimSource
    from teleview.views.overlay import draw_points, scan_pixels

    out.mkdir(parents=True, exist_ok=True)
    drift = _drift(seed, width, height)
    rig = drift.rig
    fps = min(spec.rate_hz for spec in rig.cameras.values())
    source = SimSource(duration_s=(frames + 0.5) / fps, realtime=False, drift=drift)
    lidar_name = next(iter(rig.lidars))
    rig_from_lidar = rig.lidars[lidar_name].rig_from_lidar
    latest_scan: Scan | None = None
    written: dict[str, int] = defaultdict(int)
    points_drawn: dict[str, list[int]] = defaultdict(list)
    scans = 0
    sim_end_ns = 0
    t0 = time.perf_counter()
    with Progress() as progress:
        task = progress.add_task("simulating", total=frames * len(rig.cameras))
        for sample in source:
            sim_end_ns = max(sim_end_ns, sample.capture_ns)
            if isinstance(sample, Scan):
                latest_scan, scans = sample, scans + 1
                continue
            assert isinstance(sample, Frame)
            if written[sample.camera] >= frames:
                continue
            image = sample.image
            if latest_scan is not None:
                uv, depth = scan_pixels(latest_scan.points, rig.camera(sample.camera), rig_from_lidar)
                image = draw_points(image, uv, depth, radius_px=2 if width >= 640 else 1)
                points_drawn[sample.camera].append(len(uv))
            path = out / f"{sample.camera}_{sample.seq:05d}.png"
            cv2.imwrite(str(path), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))
            written[sample.camera] += 1
            progress.advance(task)
            if all(written[c] >= frames for c in rig.cameras):
                break
    source.close()
    wall_s = time.perf_counter() - t0
    summary = {
        "cameras": {
            c: {"frames": written[c], "mean_lidar_points_drawn": float(np.mean(points_drawn[c] or [0]))}
            for c in rig.cameras
        },
        "frames_written": int(sum(written.values())),
        "scans": scans,
        "simulated_s": sim_end_ns / 1e9,
        "wall_s": wall_s,
        "realtime_factor": (sim_end_ns / 1e9) / wall_s if wall_s > 0 else float("inf"),
        "resolution": [width, height],
        "seed": seed,
        "machine": {"platform": platform.platform(), "python": platform.python_version()},
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    return summary


def run_live(
    seed: int = 0,
    width: int = 1280,
    height: int = 720,
    rerun_spawn: bool = False,
    duration_s: float = 0.0,
    host: str = "127.0.0.1",
    port: int = 8080,
    token: str | None = None,
    view_rate_hz: float = 0.0,
    transport: bool = True,
    allow_hosts: tuple[str, ...] = (),
    scan_thread: bool = True,
    foxglove_port: int | None = None,
) -> dict:
    """Run the sim in real time behind the operator console (printed URL, nothing opened), with a live rate table
    in the terminal, until Ctrl-C (or ``duration_s``). With ``transport`` the simulated site runs in its own
    process as a camera node and this process receives it as a display node on loopback (H.264 over RTP, scans
    and rig over Zenoh), as between a site and an operator. ``view_rate_hz`` 0: the derived views follow the
    cameras. ``allow_hosts``: host names the console may be opened at besides its address and localhost.
    ``foxglove_port``: also stream to Foxglove on ws://host:foxglove_port (0: any free port). Returns the
    console's final stats."""
    from rich.console import Console
    from rich.live import Live
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn
    from rich.table import Table

    from teleview.console.run import serve
    from teleview.console.server import check_can_listen
    from teleview.sim import SimSource

    check_can_listen(host, port)  # before the site starts: a busy port is said at once
    if foxglove_port is not None:
        from teleview.cli.console_cmd import check_foxglove

        check_foxglove(foxglove_port, host)  # the SDK installed, before the site starts
        check_can_listen(host, foxglove_port)

    console = Console()
    first = not kernels_cached()
    if first:
        console.print(
            "first start: teleview compiles its numba kernels once (the simulator's and the view pipeline's, "
            "about a minute on two cores); later starts load them from the cache and take seconds"
        )
    progress = Progress(
        SpinnerColumn(),
        TextColumn("{task.description}"),
        TimeElapsedColumn(),
        console=console,
        transient=True,
    )
    progress.start()
    step = progress.add_task("starting the simulated site (its own process) and the operator's display node")
    try:
        if transport:
            from teleview.sim import SimConfig
            from teleview.sources.transported import TransportedSource

            cameras = [c.name for c in SimConfig(seed=seed).cameras]
            spec = f"sim:seed={seed},width={width},height={height},realtime=true"
            source = TransportedSource(spec, cameras)
        else:
            source = SimSource(
                duration_s=duration_s or None, realtime=True, drift=_drift(seed, width, height)
            )
        if rerun_spawn:
            from teleview.sources.rerun_log import RerunTee

            source = RerunTee(source)
        progress.update(
            step,
            description="preparing the view pipeline" + (" (compiling its kernels)" if first else ""),
        )
    except BaseException:
        progress.stop()
        raise

    def table(snap: dict) -> Table:
        t = Table(title="teleview demo: simulated mine drift (Ctrl-C to stop)")
        for col in ("stream", "kind", "size", "fps", "frames", "dropped", "latency ms", "encode ms"):
            t.add_column(col, justify="right")
        for s in snap["streams"]:
            t.add_row(
                s["name"],
                s["kind"],
                f"{s['width']}x{s['height']}",
                f"{s['rate_hz']:.1f}",
                str(s["frames"]),
                str(s["dropped"]),
                "-" if s["latency_ms"] is None else f"{s['latency_ms']:.0f}",
                "-" if s["encode_ms"] is None else f"{s['encode_ms']:.1f}",
            )
        stages = "  ".join(f"{k.removesuffix('_ms')} {v:.1f}" for k, v in snap["stages_ms"].items())
        t.caption = (
            f"lidar scans {snap['scans']} · page clients {snap['clients']} · stages ms: {stages or '-'}"
        )
        return t

    live = Live(console=console, refresh_per_second=4)

    def ready(url: str) -> None:
        progress.stop()
        console.print(f"[bold]teleview console at {url}[/bold]  (open it in a browser)")
        if foxglove_port is None:
            live.start()

    def foxglove_ready(url: str) -> None:
        console.print(
            f"[bold]Foxglove at {url}[/bold]  (Foxglove app: Open connection -> Foxglove WebSocket)"
        )
        live.start()

    try:
        return serve(
            source,
            host=host,
            port=port,
            token=token,
            allow_hosts=allow_hosts,
            scan_thread=scan_thread,
            view_rate_hz=view_rate_hz,
            duration_s=duration_s,
            on_url=ready,
            on_tick=lambda snap: live.update(table(snap)),
            foxglove_port=foxglove_port,
            on_foxglove_url=foxglove_ready,
        )
    finally:
        progress.stop()
        live.stop()


def kernels_cached() -> bool:
    """Whether numba's cache holds teleview's compiled kernels (so a start needs no compilation): the index files
    numba writes beside the modules (``__pycache__``) or under ``NUMBA_CACHE_DIR``."""
    import os

    import teleview

    roots = [Path(teleview.__file__).parent]
    if os.environ.get("NUMBA_CACHE_DIR"):
        roots = [Path(os.environ["NUMBA_CACHE_DIR"])]
    return any(any(root.rglob("*novel._splat*.nbi")) for root in roots)
