"""Run one node of a topology: build it, start it, log per-frame timings and stats as JSON lines until stopped.

Log lines (one JSON object each): ``{"event": "frame", "camera", "seq", "capture_ns", "decoded_ns", "latency_ms"}``
from display nodes; ``{"event": "stage", "stage", "camera", "capture_ns", "t_ns"}`` when stage probes are on;
``{"event": "stats", "node", "t_ns", ...}`` every ``stats_interval_s`` and at the end.
"""

from __future__ import annotations

import json
import logging
import threading
import time
from dataclasses import replace
from pathlib import Path

from teleview.sensors import Scan, Source

from .camera_node import CameraNode
from .cloud_node import CloudNode, Route, Transcode
from .display_node import DisplaySource
from .topology import Topology, TopologyError

__all__ = ["build_node", "run_node", "JsonLog", "needs_source"]

log = logging.getLogger("teleview.transport.nodes")


class JsonLog:
    """Thread-safe JSON-lines writer (no-op without a path)."""

    def __init__(self, path: str | Path | None):
        self._f = open(path, "a", buffering=1 << 16) if path else None  # noqa: SIM115
        self._lock = threading.Lock()

    def write(self, obj: dict) -> None:
        if self._f is None:
            return
        line = json.dumps(obj, separators=(",", ":"))
        with self._lock:
            self._f.write(line + "\n")

    def stage(self, stage: str, camera: str, capture_ns: int, t_ns: int) -> None:
        self.write(
            {"event": "stage", "stage": stage, "camera": camera, "capture_ns": capture_ns, "t_ns": t_ns}
        )

    def flush(self) -> None:
        if self._f is not None:
            with self._lock:
                self._f.flush()

    def close(self) -> None:
        if self._f is not None:
            with self._lock:
                self._f.close()
                self._f = None


def needs_source(topo: Topology, name: str) -> str | None:
    """The source spec a camera node must be given (None for other kinds)."""
    spec = _spec(topo, name)
    return spec.source if spec.kind == "camera" else None


def _spec(topo: Topology, name: str):
    if name not in topo.nodes:
        raise TopologyError(f"{topo.path}: no node named {name!r}; nodes are {sorted(topo.nodes)}")
    return topo.nodes[name]


def _bind_address(topo: Topology, name: str) -> str:
    from .addresses import is_local, local_addresses

    host = topo.hosts[topo.nodes[name].host]
    addr = host.bind_address
    if not is_local(addr):
        raise TopologyError(
            f"{topo.path}: node {name!r} cannot listen on {addr} (host {host.name!r}): not an address of this "
            f"machine (it has {', '.join(sorted(local_addresses()))}); run the node on that host, or, where the "
            f'others reach it through NAT or a relay, set bind = "LOCAL ADDRESS" in [hosts.{host.name}]'
        )
    return addr


def processed_rig(rig, proc):
    """The rig as the receivers see it: camera models after the camera node's undistort/scale."""
    if rig is None or not proc.active:
        return rig
    from teleview.rig import Rig

    cams = {n: replace(c, model=proc.camera_model(c.model)) for n, c in rig.cameras.items()}
    return Rig(rig.name, cams, rig.lidars, rig.occluders)


def build_node(
    topo: Topology,
    name: str,
    *,
    source: Source | None = None,
    stage_log=None,
    passthrough: bool = False,
    connect_wait_s: float = 5.0,
):
    """The node object (CameraNode, CloudNode or DisplaySource) for node ``name``, not yet started.
    ``passthrough``: a display also hands over each camera's H.264 as it arrived (DisplaySource);
    ``connect_wait_s``: a display says so in the log when no camera node accepted it within this time.

    Every socket of the node binds to its host's address (or the host's ``bind``) only; TopologyError when that
    is not an address of this machine."""
    spec = _spec(topo, name)
    bind = _bind_address(topo, name)
    if spec.kind == "camera":
        if source is None:
            raise ValueError(f"camera node {name!r} needs its source ({spec.source!r}) opened")
        outputs: dict[str, list] = {}
        for s in topo.streams_from(name):
            outputs.setdefault(s.camera, []).append(topo.link(s))
        from .processing import Processing

        proc = Processing(spec.undistort, *(spec.scale or (None, None)))
        meta = None
        if spec.metadata_port:
            from .metadata import MetadataPublisher, endpoint

            meta = MetadataPublisher(
                topo.name,
                listen=[endpoint(bind, spec.metadata_port, topo.metadata_security("listener"))],
                security=topo.metadata_security("listener"),
                rig=processed_rig(getattr(source, "rig", None), proc),
            )
        return CameraNode(
            source,
            outputs,
            spec.codec,
            clock=spec.clock,
            name=name,
            stage_log=stage_log,
            metadata=meta,
            processing=proc,
            bind_address=bind,
        )
    if spec.kind == "cloud":
        ins = {s.name: s for s in topo.streams_to(name)}
        routes = []
        for cam, s_in in ins.items():
            outs = []
            for s in topo.streams_from(name):
                if s.camera == cam:
                    tc = Transcode(*s.transcode) if s.transcode else None
                    outs.append((topo.link(s), tc))
            link_in = replace(topo.link(s_in), host=bind)
            routes.append(Route(cam, link_in, outs))
        return CloudNode(routes, decoder=spec.codec, name=name, stage_log=stage_log, bind_address=bind)
    inputs = {s.name: replace(topo.link(s), host=bind) for s in topo.streams_to(name)}
    meta = None
    if topo.metadata_endpoints():
        from .metadata import MetadataSubscriber

        meta = MetadataSubscriber(
            topo.name, connect=topo.metadata_endpoints(), security=topo.metadata_security("connector")
        )
        # says so in the log when no camera node accepts us (wrong CA or credentials)
        threading.Thread(target=meta.wait_connected, args=(connect_wait_s,), daemon=True).start()
    return DisplaySource(inputs, spec.codec, stage_log=stage_log, metadata=meta, passthrough=passthrough)


def run_node(
    topo: Topology,
    name: str,
    *,
    source: Source | None = None,
    duration_s: float | None = None,
    log_path: str | Path | None = None,
    stages: bool = False,
    stats_interval_s: float = 1.0,
    on_stats=None,
    stop: threading.Event | None = None,
    shutdown_timeout_s: float = 5.0,
) -> dict:
    """Run node ``name`` until ``stop`` is set, ``duration_s`` passes or (camera) its source ends. Final stats."""
    stop = stop or threading.Event()
    jlog = JsonLog(log_path)
    node = build_node(topo, name, source=source, stage_log=jlog.stage if stages else None)
    kind = topo.nodes[name].kind
    t_end = None if duration_s is None else time.monotonic() + duration_s
    next_stats = time.monotonic() + stats_interval_s

    def emit_stats() -> dict:
        st = {"event": "stats", "node": name, "kind": kind, "t_ns": time.time_ns(), "stats": node.stats()}
        jlog.write(st)
        jlog.flush()
        if on_stats is not None:
            on_stats(st)
        return st

    try:
        if kind != "display":
            node.start()
        # receivers are listening from here on (the supervisor starts senders after this line)
        jlog.write({"event": "ready", "node": name, "kind": kind, "t_ns": time.time_ns()})
        jlog.flush()
        while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
            if kind == "display":
                frame = node.read(timeout_s=0.1)
                if isinstance(frame, Scan):
                    jlog.write(
                        {
                            "event": "scan",
                            "lidar": frame.lidar,
                            "seq": frame.seq,
                            "capture_ns": frame.capture_ns,
                            "points": len(frame),
                            "t_ns": time.time_ns(),
                        }
                    )
                elif frame is not None and node.last_timing is not None:
                    t = node.last_timing
                    jlog.write(
                        {
                            "event": "frame",
                            "camera": t.camera,
                            "seq": t.seq,
                            "capture_ns": t.capture_ns,
                            "decoded_ns": t.decoded_ns,
                            "latency_ms": round(t.latency_ms, 3),
                        }
                    )
            elif kind == "camera" and node.wait(0.1):
                break
            else:
                stop.wait(0.1)
            if time.monotonic() >= next_stats:
                emit_stats()
                next_stats += stats_interval_s
        return emit_stats()
    finally:
        jlog.flush()
        # GStreamer can hang tearing down an encoder mid-frame; the process must still end (its log is flushed)
        watchdog = threading.Timer(shutdown_timeout_s, _hard_exit, args=(name, shutdown_timeout_s))
        watchdog.daemon = True
        watchdog.start()
        (node.close if kind == "display" else node.stop)()
        watchdog.cancel()
        jlog.close()


def _hard_exit(name: str, timeout_s: float) -> None:
    import os
    import sys

    sys.stderr.write(f"[{name}] pipelines did not stop within {timeout_s:g} s: exiting anyway\n")
    sys.stderr.flush()
    os._exit(0)
