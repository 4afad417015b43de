"""Drive Debian's Firefox ESR over WebDriver BiDi (no geckodriver, no Playwright build): a small client on aiohttp.

Firefox (128 and later) speaks WebDriver BiDi itself: ``firefox-esr --headless --remote-debugging-port=0`` writes
the port it bound to ``WebDriverBiDiServer.json`` in the profile, and ``ws://127.0.0.1:PORT/session`` takes the
W3C commands (``session.new``, ``browsingContext.navigate``, ``script.callFunction``, ``input.performActions``,
``browsingContext.captureScreenshot``; https://w3c.github.io/webdriver-bidi/). ``firefox_page()`` mirrors
``console_harness.browser_page()``: a fresh profile, one page, its console messages collected; the page methods the
console tests and benchmark use (goto, evaluate, wait_for_selector, inner_text, screenshot) take Playwright's
arguments, so either browser can be handed to the same code.
"""

from __future__ import annotations

import asyncio
import base64
import contextlib
import itertools
import json
import shutil
import subprocess
import tempfile
import threading
import time
from pathlib import Path

FIREFOX = shutil.which("firefox-esr") or shutil.which("firefox")
MISSING = "firefox-esr is not installed: run `make setup` (APT_PACKAGES installs Debian's firefox-esr)"

# A test profile: no first-run pages, no updates, telemetry or remote settings, BiDi only (no CDP). The remote
# agent adds its own recommended automation prefs on top (remote.prefs.recommended).
PREFS = {
    "remote.active-protocols": 1,
    "browser.shell.checkDefaultBrowser": False,
    "browser.startup.homepage_override.mstone": "ignore",
    "browser.aboutwelcome.enabled": False,
    "startup.homepage_welcome_url": "about:blank",
    "datareporting.policy.dataSubmissionEnabled": False,
    "datareporting.healthreport.uploadEnabled": False,
    "toolkit.telemetry.enabled": False,
    "toolkit.telemetry.reportingpolicy.firstRun": False,
    "app.update.auto": False,
    "app.update.disabledForTesting": True,
    "app.normandy.enabled": False,
    "messaging-system.rsexperimentloader.enabled": False,
    "extensions.update.enabled": False,
    "browser.safebrowsing.malware.enabled": False,
    "browser.safebrowsing.phishing.enabled": False,
    "network.captive-portal-service.enabled": False,
    "network.connectivity-service.enabled": False,
    "services.settings.server": "data:,",
}

# script.callFunction body: run ``js`` (an expression, or a function called with the JSON-decoded args) in the
# page's own realm, await it, and hand back JSON text (so the result needs no BiDi RemoteValue decoding).
_CALL = (
    "async (argsJson) => {{ let r = ({js}); if (typeof r === 'function') r = r(...JSON.parse(argsJson));"
    " r = await r; return JSON.stringify(r === undefined ? null : r); }}"
)


class BidiError(RuntimeError):
    """A BiDi command failed, or a script threw in the page."""


def firefox_version() -> str:
    if FIREFOX is None:
        raise FileNotFoundError(MISSING)
    out = subprocess.run([FIREFOX, "--version"], capture_output=True, text=True, timeout=30).stdout
    return out.strip()


class FirefoxPage:
    """One headless Firefox with one top-level browsing context, driven synchronously from the test thread."""

    def __init__(self, viewport=(1600, 900), prefs=None):
        if FIREFOX is None:
            raise FileNotFoundError(MISSING)
        self.viewport = viewport
        self.prefs = {**PREFS, **(prefs or {})}
        self.console_messages: list[str] = []
        self._ids = itertools.count(1)
        self._pending: dict[int, asyncio.Future] = {}
        self._loop = asyncio.new_event_loop()
        self._thread = threading.Thread(target=self._loop.run_forever, daemon=True)
        self._proc = None
        self._profile = None
        self._session = None
        self._ws = None
        self._reader = None
        self.context = None
        self._log = None

    # -- lifecycle -------------------------------------------------------------------------------------------
    def start(self, timeout_s: float = 60.0) -> FirefoxPage:
        self._profile = Path(tempfile.mkdtemp(prefix="teleview-firefox-"))
        (self._profile / "user.js").write_text(
            "".join(f"user_pref({json.dumps(k)}, {json.dumps(v)});\n" for k, v in self.prefs.items())
        )
        self._log = open(self._profile / "firefox.log", "wb")  # noqa: SIM115 (closed in close())
        self._proc = subprocess.Popen(
            [
                FIREFOX,
                "--headless",
                "--no-remote",
                "--remote-debugging-port=0",
                "--profile",
                str(self._profile),
            ],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            stdin=subprocess.DEVNULL,
        )
        port_file = self._profile / "WebDriverBiDiServer.json"
        deadline = time.monotonic() + timeout_s
        port = None
        while port is None:
            if self._proc.poll() is not None:
                raise RuntimeError(
                    f"firefox exited with {self._proc.returncode} at start:\n{self.log_tail()}"
                )
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"firefox did not open WebDriver BiDi in {timeout_s} s:\n{self.log_tail()}"
                )
            with contextlib.suppress(FileNotFoundError, json.JSONDecodeError, KeyError):
                port = int(json.loads(port_file.read_text())["ws_port"])
            time.sleep(0.1)
        self._thread.start()
        self._run(self._connect(f"ws://127.0.0.1:{port}/session"), timeout_s)
        self.send("session.new", {"capabilities": {"alwaysMatch": {"acceptInsecureCerts": False}}})
        self.send("session.subscribe", {"events": ["log.entryAdded"]})
        tree = self.send("browsingContext.getTree", {"maxDepth": 0})
        self.context = tree["contexts"][0]["context"]
        self.send(
            "browsingContext.setViewport",
            {"context": self.context, "viewport": {"width": self.viewport[0], "height": self.viewport[1]}},
        )
        return self

    def close(self):
        if self._ws is not None:
            with contextlib.suppress(Exception):
                self.send("browser.close", {}, timeout_s=10)
            with contextlib.suppress(Exception):
                self._run(self._disconnect(), 10)
        if self._thread.is_alive():
            self._loop.call_soon_threadsafe(self._loop.stop)
            self._thread.join(timeout=10)
        if not self._thread.is_alive():
            self._loop.close()
        if self._proc is not None:
            if self._ws is None:  # never connected: nobody asked it to close
                self._proc.terminate()
            try:
                self._proc.wait(timeout=15)
            except subprocess.TimeoutExpired:
                self._proc.kill()
                self._proc.wait(timeout=15)
        if self._profile is not None:
            self._log.close()
            shutil.rmtree(self._profile, ignore_errors=True)

    def log_tail(self, n_chars: int = 4000) -> str:
        self._log.flush()
        return (self._profile / "firefox.log").read_text(errors="replace")[-n_chars:]

    # -- transport -------------------------------------------------------------------------------------------
    async def _connect(self, url):
        import aiohttp

        self._session = aiohttp.ClientSession()
        # no Origin header: Firefox's remote agent refuses WebSocket upgrades that carry one
        self._ws = await self._session.ws_connect(url, max_msg_size=0, autoping=True)
        self._reader = asyncio.ensure_future(self._read())

    async def _disconnect(self):
        if self._reader is not None:
            self._reader.cancel()
        await self._ws.close()
        await self._session.close()

    async def _read(self):
        import aiohttp

        async for msg in self._ws:
            if msg.type != aiohttp.WSMsgType.TEXT:
                break
            data = json.loads(msg.data)
            if data.get("type") == "event":
                if data.get("method") == "log.entryAdded":
                    p = data["params"]
                    self.console_messages.append(f"{p.get('level')}: {p.get('text')}")
                continue
            fut = self._pending.pop(data.get("id"), None)
            if fut is not None and not fut.done():
                fut.set_result(data)
        for fut in self._pending.values():
            if not fut.done():
                fut.set_exception(BidiError("WebDriver BiDi connection closed"))

    async def _command(self, method, params):
        cid = next(self._ids)
        fut = self._loop.create_future()
        self._pending[cid] = fut
        await self._ws.send_str(json.dumps({"id": cid, "method": method, "params": params}))
        return await fut

    def _run(self, coro, timeout_s):
        return asyncio.run_coroutine_threadsafe(coro, self._loop).result(timeout_s)

    def send(self, method: str, params: dict, timeout_s: float = 60.0) -> dict:
        """One BiDi command; returns its result, raises BidiError on an error response."""
        reply = self._run(self._command(method, params), timeout_s)
        if reply.get("type") == "error" or "error" in reply:
            raise BidiError(f"{method}: {reply.get('error')}: {reply.get('message')}")
        return reply["result"]

    # -- the page API the tests use (named like Playwright's) -------------------------------------------------
    def goto(self, url: str):
        self.send("browsingContext.navigate", {"context": self.context, "url": url, "wait": "complete"})

    def evaluate(self, js: str, *args):
        """Evaluate ``js`` in the page: an expression, or a function applied to ``args``; JSON values come back."""
        res = self.send(
            "script.callFunction",
            {
                "functionDeclaration": _CALL.format(js=js),
                "arguments": [{"type": "string", "value": json.dumps(list(args))}],
                "target": {"context": self.context},
                "awaitPromise": True,
                "resultOwnership": "none",
            },
        )
        if res["type"] == "exception":
            d = res["exceptionDetails"]
            raise BidiError(f"page script threw: {d.get('text')}")
        return json.loads(res["result"]["value"])

    def wait_for(self, js: str, *args, timeout_s: float = 30.0, poll_s: float = 0.1):
        """Poll ``js`` until it is truthy; return its value."""
        deadline = time.monotonic() + timeout_s
        while True:
            value = self.evaluate(js, *args)
            if value:
                return value
            if time.monotonic() > deadline:
                raise TimeoutError(
                    f"{js!r} stayed falsy for {timeout_s} s; console: {self.console_messages[-5:]}"
                )
            time.sleep(poll_s)

    def wait_for_selector(self, selector: str, timeout: float = 30_000):
        """Like Playwright's: ``timeout`` in milliseconds."""
        self.wait_for("(s) => document.querySelector(s) !== null", selector, timeout_s=timeout / 1000)

    def inner_text(self, selector: str) -> str:
        return self.evaluate("(s) => document.querySelector(s).innerText", selector)

    def _centre(self, selector: str) -> tuple[int, int]:
        x, y = self.evaluate(
            """(s) => { const e = document.querySelector(s); e.scrollIntoView({block: "center"});
                        const r = e.getBoundingClientRect(); return [r.left + r.width / 2, r.top + r.height / 2]; }""",
            selector,
        )
        return round(x), round(y)

    def _pointer(self, actions: list[dict]):
        source = {
            "type": "pointer",
            "id": "mouse",
            "parameters": {"pointerType": "mouse"},
            "actions": actions,
        }
        self.send("input.performActions", {"context": self.context, "actions": [source]})

    def click(self, selector: str):
        """A real mouse click at the element's centre (input.performActions), as a user makes it."""
        x, y = self._centre(selector)
        self._pointer(
            [
                {"type": "pointerMove", "x": x, "y": y},
                {"type": "pointerDown", "button": 0},
                {"type": "pointerUp", "button": 0},
            ]
        )

    def drag(self, selector: str, dx: int, dy: int, steps: int = 5):
        """Press the left button at the element's centre, move by (dx, dy) CSS pixels in ``steps`` moves, release."""
        x, y = self._centre(selector)
        moves = [
            {"type": "pointerMove", "x": x + round(dx * i / steps), "y": y + round(dy * i / steps)}
            for i in range(1, steps + 1)
        ]
        self._pointer(
            [{"type": "pointerMove", "x": x, "y": y}, {"type": "pointerDown", "button": 0}]
            + moves
            + [{"type": "pointerUp", "button": 0}]
        )

    def wheel(self, selector: str, delta_y: int):
        """One mouse-wheel scroll of ``delta_y`` pixels over the element's centre."""
        x, y = self._centre(selector)
        source = {
            "type": "wheel",
            "id": "wheel",
            "actions": [{"type": "scroll", "x": x, "y": y, "deltaX": 0, "deltaY": delta_y}],
        }
        self.send("input.performActions", {"context": self.context, "actions": [source]})

    def set_checked(self, selector: str, checked: bool):
        if self.evaluate("(s) => document.querySelector(s).checked", selector) != checked:
            self.click(selector)
        if self.evaluate("(s) => document.querySelector(s).checked", selector) != checked:
            raise BidiError(f"clicking {selector} did not make it {'checked' if checked else 'unchecked'}")

    def screenshot(self, path=None) -> bytes:
        """The viewport as PNG bytes, also written to ``path`` when given (like Playwright's)."""
        data = base64.b64decode(
            self.send("browsingContext.captureScreenshot", {"context": self.context})["data"]
        )
        if path is not None:
            Path(path).write_bytes(data)
        return data


@contextlib.contextmanager
def firefox_page(viewport=(1600, 900), prefs=None):
    page = FirefoxPage(viewport, prefs)
    try:
        yield page.start()
    finally:
        page.close()
