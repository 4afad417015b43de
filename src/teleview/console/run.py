"""Run the console: live behind the web server, or headless writing views and timing JSON."""

from __future__ import annotations

import asyncio
import json
import platform
import signal
import time
from pathlib import Path

import cv2

from teleview.sensors import Source
from teleview.views import tune_allocator

from .engine import ConsoleEngine
from .producers import make_producer
from .security import is_loopback, make_token
from .server import ConsoleServer

__all__ = ["serve", "run_server", "run_headless", "attach_foxglove"]


def run_server(server: ConsoleServer, duration_s: float = 0.0, on_url=print, on_tick=None) -> dict:
    """Run a console server (or a subclass) until Ctrl-C, SIGTERM, its source ending or ``duration_s``; returns
    its final stats. ``on_url(url)`` once it listens, ``on_tick(snapshot)`` four times a second."""

    async def main() -> dict:
        try:
            url = await server.start()
        except (
            BaseException
        ):  # cannot listen: the source (a site process, a camera) is let go, not left running
            await asyncio.get_running_loop().run_in_executor(None, server.engine.stop)
            raise
        on_url(url)
        stop = asyncio.Event()
        loop = asyncio.get_running_loop()
        for sig in (signal.SIGINT, signal.SIGTERM):
            try:
                loop.add_signal_handler(sig, stop.set)
            except (NotImplementedError, RuntimeError):
                pass
        deadline = time.monotonic() + duration_s if duration_s > 0 else None
        while not stop.is_set() and not server.engine.finished:
            if deadline and time.monotonic() > deadline:
                break
            try:
                await asyncio.wait_for(stop.wait(), 0.25)
            except TimeoutError:
                pass
            if on_tick is not None:
                on_tick(server.snapshot())
        snap = server.snapshot()
        await server.stop()
        return snap

    return asyncio.run(main())


def serve(
    source: Source,
    host: str = "127.0.0.1",
    port: int = 8080,
    token: str | None = None,
    view_rate_hz: float = 0.0,
    duration_s: float = 0.0,
    on_url=print,
    on_tick=None,
    allow_hosts: tuple[str, ...] = (),
    scan_thread: bool = True,
    foxglove_port: int | None = None,
    on_foxglove_url=print,
) -> dict:
    """Serve ``source`` at http://host:port until Ctrl-C (or ``duration_s``); returns the final stats.
    ``view_rate_hz`` 0: the derived views follow the primary camera's frames (as fast as they can be made).

    ``on_url(url)`` is called once the server listens; ``on_tick(snapshot)`` four times a second. ``allow_hosts``:
    host names the page may be opened at besides the bind address and localhost. ``scan_thread``: each scan's work
    on its own thread, so the views follow the cameras (False: each view waits for its scan's work).
    ``foxglove_port``: also serve every stream, the scans, the rig's frames and the stats to Foxglove on a
    WebSocket at ws://host:foxglove_port (0: any free port; :func:`attach_foxglove`), whose URL goes to
    ``on_foxglove_url`` right after ``on_url``."""
    if not is_loopback(host) and not token:
        token = make_token()
    tune_allocator()
    engine = ConsoleEngine(
        source,
        make_producer(source.rig, scan_thread=scan_thread, poses=source),
        on_chunk=lambda *_: None,
        view_rate_hz=view_rate_hz,
    )
    server = ConsoleServer(engine, host, port, token, allow_hosts)
    if foxglove_port is None:
        return run_server(server, duration_s=duration_s, on_url=on_url, on_tick=on_tick)
    live = attach_foxglove(server, host, foxglove_port)

    def both_urls(url: str) -> None:
        on_url(url)
        on_foxglove_url(live.url)

    try:
        return run_server(server, duration_s=duration_s, on_url=both_urls, on_tick=on_tick)
    finally:
        live.close()


def attach_foxglove(server: ConsoleServer, host: str, port: int):
    """Start a Foxglove WebSocket server on ``host``:``port`` (0: any free port) that gets everything ``server``'s
    engine makes: every stream's H.264 access units (beside the pages), each scan as the source delivers it, the
    rig's frames and ``server``'s stats. Returns the :class:`~teleview.transport.foxglove_live.FoxgloveLive`
    (the caller closes it after the server stops). When it cannot start, the engine's source is let go and the
    error raised (:class:`ListenError` when it cannot listen; ImportError without the ``[foxglove]`` extra)."""
    from teleview.transport.foxglove_live import FoxgloveListenError, FoxgloveLive

    from .server import ListenError

    engine = server.engine
    try:
        live = FoxgloveLive(
            engine.rig,
            streams=list(engine.stats),
            host=host,
            port=port,
            stats=server.snapshot,
            # a client that starts watching a stream gets a key frame now, not at the encoder's next one
            on_video_subscribe=engine.request_key_frame,
        )
    except BaseException as exc:  # the source (a site process, a camera) is let go, not left running
        engine.stop()
        if isinstance(exc, FoxgloveListenError):
            raise ListenError(str(exc)) from None
        raise
    to_pages = engine.on_chunk

    def on_chunk(name, chunk) -> None:
        to_pages(name, chunk)
        live.publish_chunk(name, chunk)

    engine.on_chunk = on_chunk
    engine.always_full = True  # Foxglove takes the full-size streams, whatever tier the pages are on
    engine.on_scan = lambda scan: live.publish_scan(scan, engine.capture_wall_ns(scan.capture_ns))
    return live


def run_headless(source: Source, out: Path, frames: int, view_rate_hz: float = 0.0) -> dict:
    """Run the console's pipeline (views and H.264 encoders) without a browser on ``frames`` frames of the first
    camera; write every view as PNG under ``out/<stream>/`` and ``out/timing.json``. Returns the timing summary."""
    out.mkdir(parents=True, exist_ok=True)
    tune_allocator()
    primary = next(iter(source.rig.cameras))
    counts: dict[str, int] = {}
    bytes_out: dict[str, int] = {}

    def on_image(name, image, capture_ns):
        counts[name] = counts.get(name, 0) + 1
        folder = out / name
        folder.mkdir(exist_ok=True)
        cv2.imwrite(str(folder / f"{counts[name]:05d}.png"), cv2.cvtColor(image, cv2.COLOR_RGB2BGR))

    def on_chunk(name, chunk):
        bytes_out[name] = bytes_out.get(name, 0) + len(chunk.data)

    engine = ConsoleEngine(
        source,
        make_producer(source.rig, poses=source),
        on_chunk=on_chunk,
        view_rate_hz=view_rate_hz,
        lossless=True,
        on_image=on_image,
    )
    t0 = time.perf_counter()
    engine.start()
    while counts.get(primary, 0) < frames and not engine.finished:
        time.sleep(0.01)
    engine.wait_idle(timeout_s=60.0)  # the views of the last frame written
    engine.stop()
    wall_s = time.perf_counter() - t0
    snap = engine.snapshot()
    snap.update(
        {
            "frames_requested": frames,
            "images_written": counts,
            "encoded_bytes": bytes_out,
            "wall_s": wall_s,
            "machine": {"platform": platform.platform(), "python": platform.python_version()},
        }
    )
    (out / "timing.json").write_text(json.dumps(snap, indent=2))
    return snap
