"""``teleview node`` and ``teleview stream``: the LIFE transport (camera, cloud and display nodes over RTP/SRT).

One command per machine: ``teleview node NAME --topology topo.toml`` runs one node; ``teleview stream up topo.toml``
runs every node meant for this machine (all of them on a one-machine setup, each in its own process, in its
network namespace when the host names one); ``teleview stream bench`` measures per-component and cumulative
capture-to-display latency for N cameras and writes JSON and a plot.
"""

from __future__ import annotations

import signal
import sys
import threading
from pathlib import Path

import typer

stream_app = typer.Typer(
    help="Run or measure a whole topology: [bold]up[/] starts this machine's nodes, [bold]bench[/] measures latency.",
    no_args_is_help=True,
)


def _open_source(spec: str, cameras, duration_s):
    if spec.startswith("pattern"):
        from teleview.transport.pattern import parse_pattern_spec

        return parse_pattern_spec(spec, cameras, duration_s=duration_s)
    from teleview.sources import open_source

    return open_source(spec)


def _print_stats(st: dict) -> None:
    stats = st["stats"]
    if st["kind"] == "display":
        parts = []
        for cam, s in stats.items():
            med = s["latency_ms_median"]
            p99 = s["latency_ms_p99"]
            lat = f"{med:.1f}/{p99:.1f} ms" if med is not None else "-"
            kf = s.get("keyframe_requests") or {}
            parts.append(
                f"{cam}: {s['frames']} frames, latency median/p99 {lat}, lost packets {s['lost_packets']}, "
                f"missing frames {s['frames_missing']}"
                + (f", keyframe requests {kf['sent']}" if kf.get("sent") else "")
            )
        typer.echo(f"[{st['node']}] " + "; ".join(parts), err=True)
    elif st["kind"] == "camera":
        kf = {c: v["honoured"] for c, v in stats.get("keyframe_requests", {}).items() if v.get("honoured")}
        typer.echo(
            f"[{st['node']}] sent {stats['sent']} dropped {stats['dropped']}"
            + (f" keyframes on request {kf}" if kf else ""),
            err=True,
        )
    else:
        typer.echo(
            f"[{st['node']}] " + ", ".join(f"{c}: lost {s['lost_packets']}" for c, s in stats.items()),
            err=True,
        )


def node(
    name: str = typer.Argument(..., help="The node's name in the topology (its \\[nodes.NAME] table)."),
    topology: Path = typer.Option(
        ..., "--topology", "-t", help="Topology TOML file (see docs/transport.md)."
    ),
    duration: float = typer.Option(None, help="Stop after this many seconds (default: run until Ctrl-C)."),
    log: Path = typer.Option(None, help="Write per-frame timings and stats as JSON lines to this file."),
    stages: bool = typer.Option(
        False, help="Also log per-frame stage times (encoded, depayloaded, decoded)."
    ),
    tracer_log: Path = typer.Option(
        None, help="Enable GStreamer's latency tracer, writing its records here."
    ),
    quiet: bool = typer.Option(False, help="Do not print stats every second."),
):
    """Run one node of a topology on this machine (camera: capture, encode, send; cloud: relay or transcode, fan
    out; display: receive, decode, report capture-to-display latency)."""
    from teleview.transport.gst import init
    from teleview.transport.topology import TopologyError, load_topology

    init(tracer_log=tracer_log)
    try:
        topo = load_topology(topology)
        from teleview.transport.nodes import needs_source, run_node

        spec = needs_source(topo, name)
        source = _open_source(spec, topo.nodes[name].cameras, duration) if spec else None
    except (TopologyError, ValueError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    # a TopologyError found while building the node (an address this machine does not have) is a user error:
    # one line and exit code 2, by the command line's error policy
    final = run_node(
        topo,
        name,
        source=source,
        duration_s=duration,
        log_path=log,
        stages=stages,
        stop=stop,
        on_stats=None if quiet else _print_stats,
    )
    if quiet:
        _print_stats(final)


def up(
    topology: Path = typer.Argument(..., help="Topology TOML file."),
    host: list[str] = typer.Option(
        None,
        "--host",
        help="Run the nodes of this host (repeatable). Default: every "
        "host whose address is on this machine (loopback or a local interface).",
    ),
    duration: float = typer.Option(None, help="Stop every node after this many seconds."),
    log_dir: Path = typer.Option(None, help="Each node writes NAME.jsonl (timings, stats) into this folder."),
    restart: bool = typer.Option(
        True,
        help="Restart a node whose process dies, after 0.5 s, doubling with each quick failure up to 10 s. "
        "A failure is quick when the node dies within 10 s of its start; after 5 quick failures in a row, or at "
        "once when a node reports a configuration error, every node is stopped and the command exits with "
        "code 1 (2 for a configuration error), naming the node and the last line it printed.",
    ),
):
    """Start every node meant for this machine, each in its own process (receivers first), and keep them running.

    A node that keeps failing is not restarted forever: see --restart."""
    from teleview.transport.supervisor import NodeFailed, Supervisor, local_hosts
    from teleview.transport.topology import TopologyError, load_topology

    try:
        topo = load_topology(topology)
    except TopologyError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from None
    hosts = set(host) if host else local_hosts(topo)
    names = topo.nodes_on(hosts)
    if not names:
        typer.echo(
            f"error: no node of {topology} runs on this machine (hosts here: {sorted(hosts)}); use --host",
            err=True,
        )
        raise typer.Exit(2)
    sup = Supervisor(topo, names, log_dir=log_dir, restart=restart)
    stop = threading.Event()
    for sig in (signal.SIGINT, signal.SIGTERM):
        signal.signal(sig, lambda *_: stop.set())
    typer.echo(f"starting {', '.join(names)}", err=True)
    try:
        sup.run(stop, duration_s=duration)
    except NodeFailed as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2 if exc.user_error else 1) from None


def bench(
    cameras: int = typer.Option(1, help="Number of cameras (each its own camera-node process)."),
    width: int = typer.Option(1280, help="Image width, pixels."),
    height: int = typer.Option(720, help="Image height, pixels."),
    fps: float = typer.Option(25.0, help="Frame rate, Hz."),
    seconds: float = typer.Option(10.0, help="Measured seconds (after a 2 s warm-up)."),
    cloud: bool = typer.Option(
        False, help="Route through a cloud node (relay; with --transcode, re-encode)."
    ),
    transcode: bool = typer.Option(False, help="The cloud node decodes and re-encodes (same size)."),
    out: Path = typer.Option(Path("transport_bench.json"), help="JSON result file."),
    plot: Path = typer.Option(None, help="Cumulative-latency plot (PNG): mean line, frames as dots."),
):
    """Measure capture-to-display latency per component and cumulatively on loopback, and write JSON (+ a plot)."""
    import json

    from teleview.transport.bench import BenchConfig, plot_cumulative, run_bench

    res = run_bench(BenchConfig(cameras, width, height, fps, seconds, cloud, transcode))
    out.parent.mkdir(parents=True, exist_ok=True)
    out.write_text(json.dumps(res, indent=1))
    dec, e2e = res["capture_to_decoded_ms"], res["end_to_end_ms"]
    typer.echo(
        f"{cameras} x {width}x{height}@{fps:g}: capture->decoded median {dec['median']:.1f} ms, p99 "
        f"{dec['p99']:.1f} ms; capture->RGB frame in Python median {e2e['median']:.1f} ms; "
        f"frames {res['frames_received']}/{res['frames_sent']}"
    )
    for st in res["stages"]:
        typer.echo(f"  {st['stage']:<12} cumulative median {st['cumulative_ms_median']:.2f} ms")
    for el in res["tracer_elements"][:12]:
        typer.echo(f"  tracer {el['element']:<24} median {el['median_ms']:.2f} ms")
    if plot:
        plot_cumulative(res, plot)
    typer.echo(f"wrote {out}")


def register(app: typer.Typer) -> None:
    app.command("node")(node)
    stream_app.command("up")(up)
    stream_app.command("bench")(bench)
    app.add_typer(stream_app, name="stream")


if __name__ == "__main__":  # pragma: no cover
    sys.exit(typer.run(node))
