"""Start a real console server (real engine, real encoders) in a thread, and a real Chromium through Playwright."""

from __future__ import annotations

import asyncio
import contextlib
import shutil
import tempfile
import threading
import time

from teleview.console.engine import ConsoleEngine
from teleview.console.producers import make_producer
from teleview.console.server import ConsoleServer

CHROMIUM = shutil.which("chromium") or "/usr/bin/chromium"
CHROMIUM_ARGS = [
    "--no-sandbox",
    "--disable-gpu",
    "--disable-quic",
    "--no-first-run",
    "--disable-background-networking",
    "--disable-component-update",
    "--disable-sync",
]


class RunningServer:
    """Run a ConsoleServer (or a subclass) on its own event loop in a thread, as a context manager."""

    def __init__(self, server):
        self.server = server
        self.engine = server.engine
        self.url = None
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._run, daemon=True)
        self.error = None

    def _run(self):
        async def main():
            try:
                self.url = await self.server.start()
            except Exception as exc:  # surfaced by __enter__
                self.error = exc
                return
            while not self._stop.is_set():
                await asyncio.sleep(0.05)
            await self.server.stop()

        asyncio.run(main())

    def __enter__(self):
        self._thread.start()
        deadline = time.monotonic() + 60
        while self.url is None and self.error is None and time.monotonic() < deadline:
            time.sleep(0.05)
        if self.error:
            raise self.error
        return self

    def __exit__(self, *exc):
        self._stop.set()
        self._thread.join(timeout=30)

    @property
    def base(self) -> str:
        return f"http://127.0.0.1:{self.server.port}"


class RunningConsole(RunningServer):
    """The operator console for ``source`` (real engine, real encoders), on any free port."""

    def __init__(
        self, source, host="127.0.0.1", token=None, producer=None, view_rate_hz=10.0, allow_hosts=()
    ):
        engine = ConsoleEngine(
            source, producer or make_producer(source.rig), on_chunk=None, view_rate_hz=view_rate_hz
        )
        super().__init__(ConsoleServer(engine, host, 0, token, allow_hosts))


@contextlib.contextmanager
def browser_page(viewport=(1600, 900)):
    from playwright.sync_api import sync_playwright

    with tempfile.TemporaryDirectory() as profile, sync_playwright() as p:
        ctx = p.chromium.launch_persistent_context(
            profile,
            executable_path=CHROMIUM,
            headless=True,
            args=CHROMIUM_ARGS,
            viewport={"width": viewport[0], "height": viewport[1]},
        )
        try:
            page = ctx.new_page()
            page.console_messages = []
            page.on("console", lambda m: page.console_messages.append(m.text))
            yield page
        finally:
            ctx.close()


# -- checks on a console page (a Playwright page or tests/firefox_harness.py's FirefoxPage: the same calls) --------
def canvas_digest(page, stream: str) -> str:
    """SHA-256 of the PNG of stream ``stream``'s tile canvas."""
    import hashlib

    data = page.evaluate(
        """(name) => document.querySelector(`.tile[data-stream="${name}"] canvas`).toDataURL('image/png')""",
        stream,
    )
    return hashlib.sha256(data.encode()).hexdigest()


def frames_shown(page, stream: str) -> int:
    """Frames the page has presented for ``stream`` so far."""
    return page.evaluate("(s) => (window.teleview.summary()[s] || {frames: 0}).frames", stream)


def wait_frames(page, stream: str, more_than: int, timeout_s: float = 30.0) -> int:
    """Wait until ``stream`` has presented more than ``more_than`` frames; its count, or AssertionError."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        n = frames_shown(page, stream)
        if n > more_than:
            return n
        time.sleep(0.1)
    raise AssertionError(
        f"stream {stream} did not advance past {more_than} frames in {timeout_s} s; "
        f"summary {page.evaluate('window.teleview.summary()')}"
    )


def assert_every_stream_advances(page, streams, within_s: float = 20.0) -> None:
    """Every stream presents more frames and its picture changes (the sim's people and vehicle move, so each
    picture changes within a few seconds: they walk in)."""
    first = {s: wait_frames(page, s, 2) for s in streams}
    digests = {s: canvas_digest(page, s) for s in streams}
    for s in streams:
        wait_frames(page, s, first[s] + 5)
    unchanged = set(streams)
    deadline = time.monotonic() + within_s
    while unchanged and time.monotonic() < deadline:
        unchanged = {s for s in unchanged if canvas_digest(page, s) == digests[s]}
        time.sleep(0.5)
    assert not unchanged, f"pictures did not change: {unchanged}"


# -- watching a live page over a window of time (tests/test_console_live.py) ------------------------------------
def page_streams(page) -> list[str]:
    """The page's streams, in tile order."""
    return page.evaluate("window.teleview.state.streams.map(s => s.info.name)")


def page_now_ms(page) -> float:
    """The page's wall clock (ms since the epoch), the clock ``window.teleview.drain()`` stamps frames with."""
    return page.evaluate("performance.timeOrigin + performance.now()")


class PageWatch:
    """What a page presented over a window: ``frames[stream]`` the (wall ms, capture-to-glass latency ms) of every
    frame it presented, ``start_ms``/``end_ms`` the window on the page's clock, and what was seen at each poll:
    ``stale_seen`` (streams whose tile was marked stale), ``flows`` (``window.teleview.flow()``), ``banner_seen``
    (the #degraded banner visible), ``first``/``last`` (``window.teleview.summary()``)."""

    def __init__(self, streams):
        self.frames: dict[str, list[tuple[float, float]]] = {s: [] for s in streams}
        self.stale_seen: set[str] = set()
        self.flows: list[dict] = []
        self.banner_seen = False
        self.start_ms = self.end_ms = 0.0
        self.first: dict = {}
        self.last: dict = {}

    def largest_gap_s(self, stream: str) -> float:
        """The longest time in the window without a new frame of ``stream`` (from the window's start, between
        frames, to its end): the whole window for a stream that presented nothing."""
        times = [self.start_ms] + sorted(t for t, _ in self.frames[stream]) + [self.end_ms]
        return max(b - a for a, b in zip(times, times[1:], strict=False)) / 1e3

    def stalled(self, max_gap_s: float) -> dict[str, float]:
        """Streams that went longer than ``max_gap_s`` without a new frame: stream -> its largest gap (s)."""
        gaps = {s: self.largest_gap_s(s) for s in self.frames}
        return {s: round(g, 2) for s, g in gaps.items() if g > max_gap_s}

    def degraded_seen(self) -> bool:
        return any(f and f.get("degraded") for f in self.flows)

    def skipped_in_window(self) -> int:
        """Frames skipped while watching: by the server for this page (flow) and by the page itself (summary)."""
        server = [f["skipped"] + f.get("dropped", 0) for f in self.flows if f]
        page = sum(v["skipped"] for v in self.last.values()) - sum(v["skipped"] for v in self.first.values())
        return (max(server) - min(server) if server else 0) + page


def watch_page(page, seconds: float, poll_s: float = 0.5) -> PageWatch:
    """Watch ``page`` for ``seconds``: every frame presented in that time (frames presented before are drained
    and dropped), and the page's stale marks, flow state and degraded banner at every poll (one evaluate a poll,
    so that a throttled page is not slowed further by being watched)."""
    poll = """() => ({now: performance.timeOrigin + performance.now(), frames: window.teleview.drain(),
        summary: window.teleview.summary(), flow: window.teleview.flow(),
        banner: (() => { const el = document.getElementById("degraded");
                         return !!el && !el.hidden && el.getClientRects().length > 0; })()})"""
    first = page.evaluate(poll)
    w = PageWatch(first["summary"])
    w.start_ms, w.first = first["now"], first["summary"]
    deadline = time.monotonic() + seconds
    while True:
        time.sleep(poll_s)
        p = page.evaluate(poll)
        for s, log in p["frames"].items():
            w.frames.setdefault(s, []).extend((t, lat) for t, lat in log)
        w.last, w.end_ms = p["summary"], p["now"]
        w.stale_seen |= {s for s, v in w.last.items() if v["stale"]}
        w.flows.append(p["flow"])
        w.banner_seen |= p["banner"]
        if time.monotonic() >= deadline:
            return w


def latency_trend(samples) -> tuple[float, float]:
    """(median latency ms, least-squares slope of latency over wall time in ms per s) of (wall ms, latency ms)
    samples."""
    import numpy as np

    a = np.asarray(samples, float)
    if len(a) < 3:
        raise AssertionError(f"too few samples for a latency trend: {len(a)}")
    t_s = (a[:, 0] - a[0, 0]) / 1e3
    slope = np.polyfit(t_s, a[:, 1], 1)[0]
    return float(np.median(a[:, 1])), float(slope)
