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

    def __init__(self, source, host="127.0.0.1", token=None, producer=None, view_rate_hz=10.0):
        engine = ConsoleEngine(
            source, producer or make_producer(source.rig), on_chunk=None, view_rate_hz=view_rate_hz
        )
        super().__init__(ConsoleServer(engine, host, 0, token))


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
