"""The console's web server (aiohttp): the page, its static files, one WebSocket per page, a stats endpoint.

Binds 127.0.0.1 by default. Every HTTP request and WebSocket handshake must name an allowed Host and, when it
carries an Origin, come from this server's own page; any bind beyond loopback also requires a token (see
:mod:`teleview.console.security`). Static files are served only from the package's own ``static`` folder.

Each WebSocket is a session the server issued (its id in ``hello``). One session at a time is in control: the
first page to connect, or the page that sent ``{"type": "take_control"}`` last (the page that lost control is
told, ``{"type": "control", ...}``). Messages that change the site from any other page are rejected. Every
rejected request or message is counted by reason (``rejected`` in the stats) and answered, never a traceback.
"""

from __future__ import annotations

import asyncio
import collections
import errno
import json
import logging
import secrets
import time
import weakref
from dataclasses import dataclass, field
from pathlib import Path

from aiohttp import WSMsgType, web
from aiohttp.http_exceptions import HttpProcessingError

from teleview.errors import UserError
from teleview.transport.h264_encoder import EncodedChunk

from .engine import ConsoleEngine
from .protocol import ControlError, pack_chunk, parse_ack, parse_control
from .security import COOKIE, AccessPolicy, is_loopback, token_matches

log = logging.getLogger(__name__)

STATIC = (Path(__file__).parent / "static").resolve()
CONTENT_TYPES = {
    ".html": "text/html",
    ".js": "text/javascript",
    ".css": "text/css",
    ".png": "image/png",
    ".svg": "image/svg+xml",
    ".json": "application/json",
    ".ico": "image/x-icon",
}
CLIENT_QUEUE = 12
#: the largest WebSocket message a page may send; a larger one closes its connection (counted)
MAX_WS_MESSAGE = 1 << 16
#: pages connected at once at most; one more is refused (503) until one leaves
MAX_PAGES = 16
#: a page whose oldest unacknowledged chunk is older than this is behind: its streams skip to their next key frame
BACKLOG_S = 0.15
#: ... and a key frame waits while the backlog is older than this, or larger than BACKLOG_BYTES
KEY_BACKLOG_S = 0.3
BACKLOG_BYTES = 1 << 20
#: a page that skipped frames within this many seconds is told it is degraded
DEGRADED_HOLD_S = 2.0
#: at most one key frame asked for per stream and page in this many seconds when a skipping page catches up
KEY_REQUEST_INTERVAL_S = 0.5
#: a page behind for this long on the full tier moves to the low tier (every stream smaller, at a low bitrate)
DOWNGRADE_S = 1.0
#: a page that kept up on the low tier this long tries the full tier again (doubled after each failed try)
UPGRADE_S = 15.0
#: a page back on the full tier that falls behind again within this many seconds counts as a failed try
TIER_PROBATION_S = 30.0

__all__ = ["ConsoleServer", "ListenError", "check_can_listen"]


class ListenError(UserError, ValueError):
    """The server cannot listen where it was asked to (the port in use, an address this machine does not have)."""


_RUNNING: weakref.WeakSet = weakref.WeakSet()


def check_can_listen(host: str, port: int) -> None:
    """Raise :class:`ListenError` now when ``host``:``port`` cannot be listened on (before slow start-up work)."""
    import socket

    if port == 0:
        return
    try:
        infos = socket.getaddrinfo(host, port, type=socket.SOCK_STREAM)
        family, _, _, _, addr = infos[0]
        with socket.socket(family, socket.SOCK_STREAM) as s:
            s.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
            s.bind(addr)
    except OSError as exc:
        raise _listen_error(host, port, exc) from None


def _listen_error(host: str, port: int, exc: OSError) -> ListenError:
    busy = exc.errno == errno.EADDRINUSE
    return ListenError(
        f"cannot listen on {host}:{port}: {exc.strerror or exc}"
        + (" (another program uses the port: pass --port)" if busy else "")
    )


class _OneLineHttpErrors(logging.Filter):
    """aiohttp logs a request it cannot parse (a line too long, too many headers, not HTTP) with a traceback
    after answering it 400: make that one line, and count it as rejected by the servers running."""

    def filter(self, record: logging.LogRecord) -> bool:
        exc = record.exc_info[1] if record.exc_info else None
        if isinstance(exc, HttpProcessingError):
            for server in list(_RUNNING):
                server.rejected["malformed"] += 1
            message = " ".join(str(exc.message).split())[:200]
            record.msg, record.args, record.exc_info, record.exc_text = (
                "refused a malformed request (%s): %s",
                (exc.code, message),
                None,
                None,
            )
            record.levelno, record.levelname = logging.INFO, "INFO"
        return True


_HTTP_ERRORS_FILTER = _OneLineHttpErrors()


@dataclass(eq=False)
class _Client:
    """One page. Flow control: the page acknowledges the binary bytes it has taken (``ack``); what it has not
    acknowledged is its backlog (socket buffers, the network, the browser's own queue). A page that never sends an
    ack gets everything, bounded only by ``queue``."""

    ws: web.WebSocketResponse
    #: the session id the server issued this page (in its ``hello``)
    session: str = field(default_factory=lambda: secrets.token_hex(8))
    queue: asyncio.Queue = field(default_factory=lambda: asyncio.Queue(maxsize=CLIENT_QUEUE))
    #: streams that lost a chunk: wait for their next key frame before sending more
    waiting_key: set[str] = field(default_factory=set)
    dropped: int = 0
    #: chunks not sent because the page was behind (skipped to the next key frame)
    skipped: int = 0
    sent_bytes: int = 0
    acked_bytes: int = 0
    acks: int = 0
    #: (bytes sent up to and including a chunk, monotonic time it was queued), oldest first, not yet acknowledged
    inflight: collections.deque = field(default_factory=collections.deque)
    #: view stream -> the width this page shows it at (device pixels), from its ``display`` messages
    display: dict = field(default_factory=dict)
    last_skip: float = -1e9
    key_asked: dict = field(default_factory=dict)
    #: 0: the full streams; 1: the low tier (a slow link or browser)
    tier: int = 0
    #: since when the page has been behind (None while it keeps up), and since when on its tier
    behind_since: float | None = None
    tier_since: float = 0.0
    upgrade_fails: int = 0

    def backlog_s(self, now: float) -> float:
        return now - self.inflight[0][1] if self.inflight else 0.0

    def acknowledge(self, total_bytes: int) -> None:
        self.acks += 1
        self.acked_bytes = max(self.acked_bytes, min(total_bytes, self.sent_bytes))
        while self.inflight and self.inflight[0][0] <= self.acked_bytes:
            self.inflight.popleft()

    def degraded(self, now: float) -> bool:
        return now - self.last_skip < DEGRADED_HOLD_S

    def flow(self, now: float) -> dict:
        """What the page is told about its own stream: backlog, skips, degraded."""
        return {
            "degraded": self.degraded(now) or self.tier > 0,
            "tier": self.tier,
            "skipped": self.skipped,
            "dropped": self.dropped,
            "backlog_ms": round(self.backlog_s(now) * 1e3, 1),
            "backlog_bytes": self.sent_bytes - self.acked_bytes if self.acks else None,
        }


class ConsoleServer:
    """Serve ``engine``'s streams to browsers. ``token`` is required when ``host`` is not loopback."""

    #: a page that stays behind may be moved to the low tier (smaller streams at a low bitrate)
    low_tier_allowed = True
    #: how old a page's unacknowledged backlog may grow before its streams skip, and before key frames wait (s)
    backlog_s = BACKLOG_S
    key_backlog_s = KEY_BACKLOG_S
    #: message types that change the site: accepted only from the page in control
    control_types = frozenset({"toggle", "novel_pose"})
    #: what the message parser raises for a malformed message
    parse_errors: tuple[type[Exception], ...] = (ControlError,)

    def __init__(
        self,
        engine: ConsoleEngine,
        host: str = "127.0.0.1",
        port: int = 8080,
        token: str | None = None,
        allow_hosts: tuple[str, ...] = (),
    ):
        if not is_loopback(host) and not token:
            raise ValueError(
                f"binding {host} (not loopback) requires a token: pass --token or let teleview make one"
            )
        self.engine = engine
        self.host, self.port, self.token = host, port, token
        self.policy = AccessPolicy(host, port, tuple(allow_hosts))
        self.clients: set[_Client] = set()
        #: the page in control (None: nobody; the next page to connect or take over gets it)
        self.controller: _Client | None = None
        self.stream_names = list(engine.stats)
        #: rejected WebSocket messages (all reasons) and, by reason, every rejected request or message
        self.control_errors = 0
        self.rejected: collections.Counter = collections.Counter()
        self.loop: asyncio.AbstractEventLoop | None = None
        self._seq: dict[str, int] = {n: 0 for n in self.stream_names}
        self.app = web.Application(middlewares=[self._guard, self._auth])
        self.app.router.add_get("/", self._index)
        self.app.router.add_get("/ws", self._ws)
        self.app.router.add_get("/api/stats", self._stats)
        self.app.router.add_get("/static/{path:.*}", self._static)
        self._runner: web.AppRunner | None = None
        self._stats_task: asyncio.Task | None = None
        engine.on_chunk = self.publish_threadsafe
        engine.on_low_chunk = self.publish_low_threadsafe
        engine.on_stream_change = self._stream_changed_threadsafe

    # -- security ---------------------------------------------------------------------------------------------
    def _refuse(self, reason: str, status: int, text: str) -> web.Response:
        self.rejected[reason] += 1
        log.info("refused a request: %s", text)
        return web.Response(status=status, text=f"{status}: {text}\n")

    @web.middleware
    async def _guard(self, request: web.Request, handler):
        """Host, Origin and malformed paths, before the token and before any handler."""
        headers = request.headers
        if len(headers.getall("Host", [])) > 1 or len(headers.getall("Origin", [])) > 1:
            return self._refuse("malformed", 400, "repeated Host or Origin header")
        refused = self.policy.check_host(headers.get("Host"))
        if refused is not None:
            return self._refuse("host", *refused)
        why = self.policy.check_origin(headers.get("Origin"))
        if why is not None:
            return self._refuse("origin", 403, why)
        if any(ord(c) < 0x20 or c == "\x7f" for c in request.path):
            return self._refuse("malformed", 400, "control characters in the path")
        return await handler(request)

    @web.middleware
    async def _auth(self, request: web.Request, handler):
        if self.token is None:
            return await handler(request)
        given = request.query.get("token")
        header = request.headers.get("Authorization", "")
        if header.startswith("Bearer "):
            given = given or header[7:]
        given = given or request.cookies.get(COOKIE)
        if not token_matches(self.token, given):
            return self._refuse("token", 401, "a valid token is required (?token=... as printed at start)")
        response = await handler(request)
        if request.query.get("token") and isinstance(response, web.Response | web.FileResponse):
            response.set_cookie(COOKIE, self.token, httponly=True, samesite="Strict")
        return response

    # -- HTTP -------------------------------------------------------------------------------------------------
    async def _index(self, request: web.Request) -> web.StreamResponse:
        return self._file("index.html")

    async def _static(self, request: web.Request) -> web.StreamResponse:
        return self._file(request.match_info["path"])

    #: the folder the page's files are served from
    static_root = STATIC

    def _file(self, relative: str) -> web.StreamResponse:
        return self._send_file(self._find(self.static_root, relative))

    @staticmethod
    def _find(root: Path, relative: str) -> Path:
        """``root / relative`` when that is a file inside ``root``; else a 404 (never a 500: an over-long or
        unreadable name is not found either)."""
        try:
            if len(relative) > 512:
                raise OSError("name too long")
            candidate = (root / relative).resolve()
            if root in candidate.parents and candidate.is_file():
                return candidate
        except (OSError, ValueError):
            pass
        raise web.HTTPNotFound(text="404: not found\n")

    @staticmethod
    def _send_file(candidate: Path) -> web.Response:
        return web.Response(
            body=candidate.read_bytes(),
            content_type=CONTENT_TYPES.get(candidate.suffix, "application/octet-stream"),
            headers={"Cache-Control": "no-store"},
        )

    async def _stats(self, request: web.Request) -> web.Response:
        return web.json_response(self.snapshot())

    def snapshot(self) -> dict:
        snap = self.engine.snapshot()
        snap["clients"] = len(self.clients)
        now = time.monotonic()
        snap["pages"] = [c.flow(now) for c in list(self.clients)]
        snap["control_errors"] = self.control_errors
        snap["rejected"] = dict(self.rejected)
        snap["controlled"] = self.controller is not None
        snap["server_ns"] = time.time_ns()
        return snap

    # -- WebSocket --------------------------------------------------------------------------------------------
    def _hello(self) -> dict:
        p = self.engine.producer
        return {
            "type": "hello",
            "streams": [self.engine.stats[n].as_dict() for n in self.stream_names],
            "augmentations": dict(p.augmentations),
            "novel_views": {k: dict(v) for k, v in p.novel_views.items()},
            "codec": "avc1.42E01F",
        }

    async def _ws(self, request: web.Request) -> web.StreamResponse:
        if len(self.clients) >= MAX_PAGES:
            return self._refuse("too_many_pages", 503, f"{MAX_PAGES} pages are connected already; close one")
        ws = web.WebSocketResponse(heartbeat=20, max_msg_size=MAX_WS_MESSAGE)
        await ws.prepare(request)
        client = _Client(ws, waiting_key=set(self.stream_names))
        self.clients.add(client)
        self._tiers_changed()
        self.engine.request_key_frame()
        sender = asyncio.create_task(self._send_loop(client))
        try:
            if self.controller is None:
                self._set_controller(client)
            hello = self._hello()
            hello["session"] = client.session
            hello["control"] = self._control_state(client)
            await ws.send_str(json.dumps(hello))
            async for msg in ws:
                if msg.type == WSMsgType.TEXT:
                    await self._message(client, msg.data)
                elif msg.type == WSMsgType.BINARY:
                    await self._reject(client, "binary", "binary messages are not accepted")
                elif msg.type == WSMsgType.ERROR:  # too large, or not a WebSocket frame: the socket closes
                    self.control_errors += 1
                    self.rejected["protocol"] += 1
                    log.info("closed a page's socket: %s", ws.exception())
        finally:
            self.clients.discard(client)
            self._tiers_changed()
            sender.cancel()
            if client is self.controller:
                self._set_controller(None)
            if client.display:
                self._display_widths()
        return ws

    # -- sessions and control -----------------------------------------------------------------------------------
    def _control_state(self, client: _Client) -> dict:
        return {"you": client is self.controller, "held": self.controller is not None}

    def _set_controller(self, client: _Client | None) -> None:
        """Give control to ``client`` (None: nobody) and tell every other page."""
        previous, self.controller = self.controller, client
        self._controller_changed()
        for other in list(self.clients):
            if other is client:
                continue
            body = {"type": "control", **self._control_state(other), "taken": other is previous}
            if not other.queue.full():
                other.queue.put_nowait(json.dumps(body))

    def _controller_changed(self) -> None:
        """Called whenever control changes hands (subclasses reset what the last controller held)."""

    async def _reject(self, client: _Client, reason: str, message: str) -> None:
        self.control_errors += 1
        self.rejected[reason] += 1
        await client.ws.send_str(json.dumps({"type": "error", "reason": reason, "message": message}))

    def _parse(self, text: str):
        p = self.engine.producer
        return parse_control(text, set(p.augmentations), set(p.novel_views))

    async def _message(self, client: _Client, text: str) -> None:
        """One text message from a page: an ack, a take-over, or a control message (validated, and accepted
        only from the page in control when it changes the site)."""
        if self._ack(client, text):
            return
        try:
            ctl = self._parse(text)
        except self.parse_errors as exc:
            await self._reject(client, "malformed", str(exc))
            return
        if ctl.type == "take_control":
            if client is not self.controller:
                self._set_controller(client)
            await client.ws.send_str(json.dumps({"type": "control", **self._control_state(client)}))
            return
        if ctl.type in self.control_types and client is not self.controller:
            await self._reject(
                client,
                "not_in_control",
                f"{ctl.type}: another page is in control (take control to change anything)",
            )
            return
        await self._control(client, ctl)

    def _ack(self, client: _Client, text: str) -> bool:
        """Take a flow-control ack (``{"type": "ack", "bytes": N}``, N the binary bytes the page has received);
        False for any other message. A page that is no longer behind gets key frames for the streams it skipped."""
        if len(text) > 64 or '"ack"' not in text:
            return False
        ack = parse_ack(text)
        if ack is None:
            return False
        client.acknowledge(ack)
        now = time.monotonic()
        if client.waiting_key and client.backlog_s(now) < self.backlog_s:
            for stream in list(client.waiting_key):
                if now - client.key_asked.get(stream, -1e9) > KEY_REQUEST_INTERVAL_S:
                    client.key_asked[stream] = now
                    self.engine.request_key_frame(stream, client.tier)
        return True

    async def _control(self, client: _Client, ctl) -> None:
        """Apply one validated control message."""
        p = self.engine.producer
        if ctl.type == "toggle":
            p.set_augmentation(ctl.body["augmentation"], ctl.body["enabled"])
            await client.ws.send_str(json.dumps({"type": "ack", "augmentations": dict(p.augmentations)}))
        elif ctl.type == "novel_pose":
            body = dict(ctl.body)
            p.set_novel_pose(body.pop("view"), body)
        elif ctl.type == "ping":
            await client.ws.send_str(
                json.dumps({"type": "pong", "client_ms": ctl.body["client_ms"], "server_ns": time.time_ns()})
            )
        elif ctl.type == "display":
            client.display = {k: v for k, v in ctl.body["streams"].items() if k in p.streams}
            self._display_widths()
        elif ctl.type == "latency_report":
            for name, ms in ctl.body["streams"].items():
                if name in self.engine.stats:
                    self.engine.stats[name].browser_latency_ms = round(ms, 2)

    def _display_widths(self) -> None:
        """Each view stream no wider than the widest page shows it (a page that has not said: its own width)."""
        for stream in self.engine.producer.streams:
            widths = [c.display.get(stream) for c in self.clients]
            self.engine.set_display_width(stream, None if not widths or None in widths else max(widths))

    async def _send_loop(self, client: _Client) -> None:
        while True:
            payload = await client.queue.get()
            try:
                if isinstance(payload, bytes):
                    await client.ws.send_bytes(payload)
                else:
                    await client.ws.send_str(payload)
            except (ConnectionResetError, RuntimeError):
                return

    def _stream_changed_threadsafe(self, stream: str) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._stream_changed, stream)

    def _stream_changed(self, stream: str) -> None:
        """Tell every page a stream's new size; each waits for its next key frame (made at the new size)."""
        text = json.dumps({"type": "stream", **self.engine.stats[stream].as_dict()})
        for client in list(self.clients):
            client.waiting_key.add(stream)
            if not client.queue.full():
                client.queue.put_nowait(text)

    def publish_threadsafe(self, stream: str, chunk: EncodedChunk) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._publish, stream, chunk)

    def publish_low_threadsafe(self, stream: str, chunk: EncodedChunk) -> None:
        if self.loop is not None:
            self.loop.call_soon_threadsafe(self._publish, stream, chunk, 1)

    def _set_tier(self, client: _Client, tier: int, now: float) -> None:
        """Move a page to ``tier``: it is told first, then gets each stream from that tier's next key frame."""
        if (
            client.tier == 0
            and tier == 1
            and client.tier_since > 0
            and now - client.tier_since < TIER_PROBATION_S
        ):
            client.upgrade_fails += 1  # the full tier failed again soon after a try: wait longer next time
        client.tier, client.tier_since, client.behind_since = tier, now, None
        client.waiting_key = set(self.stream_names)
        try:
            client.queue.put_nowait(json.dumps({"type": "tier", "tier": tier}))
        except asyncio.QueueFull:
            pass
        self._tiers_changed()
        self.engine.request_key_frame(None, tier)

    def _tiers_changed(self) -> None:
        """The engine encodes the low tier while a page is on it, and the full tier while a page is on that (or no
        page is connected)."""
        self.engine.low_tier = any(c.tier == 1 for c in self.clients)
        self.engine.full_tier = not self.clients or any(c.tier == 0 for c in self.clients)

    def _publish(self, stream: str, chunk: EncodedChunk, tier: int = 0) -> None:
        now = time.monotonic()
        message = None
        for client in list(self.clients):
            if client.tier != tier:
                continue
            if message is None:
                seq = self._seq[stream] = self._seq[stream] + 1
                message = pack_chunk(
                    self.stream_names.index(stream),
                    chunk.key,
                    seq,
                    chunk.capture_ns,
                    time.time_ns(),
                    chunk.data,
                )
            backlog = client.backlog_s(now)
            unacked = client.sent_bytes - client.acked_bytes
            behind = client.acks > 0 and (backlog > self.backlog_s or unacked > BACKLOG_BYTES)
            if client.acks:
                if not behind:
                    client.behind_since = None
                    if (
                        client.tier == 0
                        and client.upgrade_fails
                        and now - client.tier_since > TIER_PROBATION_S
                    ):
                        client.upgrade_fails = 0
                    if client.tier == 1 and now - client.tier_since > UPGRADE_S * 2**client.upgrade_fails:
                        self._set_tier(client, 0, now)
                        continue
                elif client.behind_since is None:
                    client.behind_since = now
                elif client.tier == 0 and self.low_tier_allowed and now - client.behind_since > DOWNGRADE_S:
                    self._set_tier(client, 1, now)
                    continue
            if stream in client.waiting_key:
                if not chunk.key:
                    continue
                if behind and (backlog > self.key_backlog_s or unacked > BACKLOG_BYTES):
                    client.skipped += 1  # even a key frame waits until the page has caught up
                    client.last_skip = now
                    continue
                client.waiting_key.discard(stream)
            elif behind and not chunk.key:  # the page is behind: this stream skips to its next key frame
                client.skipped += 1
                client.last_skip = now
                client.waiting_key.add(stream)
                continue
            try:
                client.queue.put_nowait(message)
            except asyncio.QueueFull:  # a slow page: drop, and resume this stream at its next key frame
                client.dropped += 1
                client.last_skip = now
                client.waiting_key.add(stream)
                self.engine.request_key_frame(stream, tier)
                continue
            client.sent_bytes += len(message)
            if client.acks:
                client.inflight.append((client.sent_bytes, now))

    async def _stats_loop(self) -> None:
        while True:
            await asyncio.sleep(0.5)
            snap = self.snapshot()
            now = time.monotonic()
            for client in list(self.clients):
                if not client.queue.full():
                    client.queue.put_nowait(json.dumps({"type": "stats", **snap, "client": client.flow(now)}))

    # -- lifecycle --------------------------------------------------------------------------------------------
    async def start(self) -> str:
        self.loop = asyncio.get_running_loop()
        logging.getLogger("aiohttp.server").addFilter(_HTTP_ERRORS_FILTER)
        _RUNNING.add(self)
        self._runner = web.AppRunner(self.app, access_log=None)
        await self._runner.setup()
        site = web.TCPSite(self._runner, self.host, self.port)
        try:
            await site.start()
        except OSError as exc:
            await self._runner.cleanup()
            raise _listen_error(self.host, self.port, exc) from None
        if self.port == 0:
            self.port = self._runner.addresses[0][1]
        self.policy.port = self.port
        self._stats_task = asyncio.create_task(self._stats_loop())
        self.engine.start()
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"http://{host}:{self.port}/" + (f"?token={self.token}" if self.token else "")

    async def stop(self) -> None:
        _RUNNING.discard(self)
        if self._stats_task:
            self._stats_task.cancel()
        for client in list(self.clients):
            await client.ws.close()
        if self._runner:
            await self._runner.cleanup()
        await asyncio.get_running_loop().run_in_executor(None, self.engine.stop)
