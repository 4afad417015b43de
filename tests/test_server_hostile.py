"""Hostile requests and messages against the real console and immersive servers, sent byte for byte on raw sockets
(tests/raw_ws.py): foreign Host and Origin, malformed requests, oversized, deeply nested and huge-number messages,
control from a page that is not in control, reload and take-over. Each test states what the server must answer;
the expected answers follow the HTTP (RFC 9110), WebSocket (RFC 6455) and Origin (RFC 6454) rules."""

from __future__ import annotations

import json
import time

import pytest
import raw_ws
from console_harness import RunningConsole, RunningServer
from raw_ws import RawWebSocket

from teleview.console.immersive_app import make_immersive
from teleview.transport.gst_source import GstCameraSource

PATTERN = "videotestsrc pattern=ball is-live=true ! video/x-raw,width=160,height=120,framerate=25/1"


def _console(**kw):
    return RunningConsole(GstCameraSource(PATTERN, "cam_a"), **kw)


def _immersive(**kw):
    return RunningServer(make_immersive(width=96, height=54, rate_hz=20, port=0, **kw))


SERVERS = {"console": _console, "immersive": _immersive}


@pytest.fixture(params=sorted(SERVERS), scope="module")
def running(request):
    with SERVERS[request.param]() as r:
        yield r


@pytest.fixture(autouse=True)
def no_traceback_logged(caplog):
    """Whatever a test sends, the servers log no traceback (aiohttp logs an unhandled handler error with one)."""
    yield
    tracebacks = [r for r in caplog.records if r.exc_info or "Traceback" in r.getMessage()]
    assert not tracebacks, [r.getMessage() for r in tracebacks]


def _rejected(r, reason: str) -> int:
    return r.server.rejected.get(reason, 0)


# -- Host (DNS rebinding) ---------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "host",
    [
        "evil.example",
        "evil.example:{port}",
        "127.0.0.1.evil.example",
        "localhost.evil.example:{port}",
        "0x7f000001.example",
    ],
)
@pytest.mark.parametrize("path", ["/", "/api/stats", "/static/style.css", "/ws"])
def test_a_foreign_host_name_is_refused(running, host, path):
    port = running.server.port
    before = _rejected(running, "host")
    status, body = raw_ws.get(port, path, {"Host": host.format(port=port)})
    assert status == 403, (host, path, status)
    assert b"--allow-host" in body  # the refusal says how to allow a name on purpose
    assert _rejected(running, "host") == before + 1


@pytest.mark.parametrize(
    "host", ["127.0.0.1:{port}", "localhost:{port}", "LOCALHOST", "[::1]:{port}", "127.0.0.2:{port}"]
)
def test_loopback_names_are_served(running, host):
    port = running.server.port
    status, _ = raw_ws.get(port, "/api/stats", {"Host": host.format(port=port)})
    assert status == 200, host


@pytest.mark.parametrize(
    "request_bytes",
    [
        b"GET /api/stats HTTP/1.0\r\n\r\n",  # no Host at all
        b"GET /api/stats HTTP/1.1\r\nHost: a b\r\nConnection: close\r\n\r\n",
        b"GET /api/stats HTTP/1.1\r\nHost: x/y@z\r\nConnection: close\r\n\r\n",
        b"GET /api/stats HTTP/1.1\r\nHost: 127.0.0.1\r\nHost: evil.example\r\nConnection: close\r\n\r\n",
        b"GET /api/stats HTTP/1.1\r\nHost: 127.0.0.1:notaport\r\nConnection: close\r\n\r\n",
    ],
)
def test_missing_malformed_or_repeated_host_is_a_400(running, request_bytes):
    status, _ = raw_ws.raw_http(running.server.port, request_bytes)
    assert status == 400, request_bytes


def test_a_host_the_user_allowed_is_served():
    with _console(allow_hosts=("console.site.example",)) as r:
        port = r.server.port
        assert raw_ws.get(port, "/api/stats", {"Host": f"console.site.example:{port}"})[0] == 200
        assert raw_ws.get(port, "/api/stats", {"Host": f"other.site.example:{port}"})[0] == 403
        ws = RawWebSocket(
            port, headers={"Host": "console.site.example", "Origin": "https://console.site.example"}
        )
        assert ws.status == 101  # a proxy's name: any port
        ws.close()


# -- Origin (a page from another site) -------------------------------------------------------------------------
@pytest.mark.parametrize(
    "origin",
    [
        "http://evil.example",
        "null",
        "http://127.0.0.1:1",
        "http://localhost:{other}",
        "file://",
        "chrome-extension://abc",
        "http://127.0.0.1:{port}/x",
        "http://evil.example:{port}",
        "ftp://127.0.0.1:{port}",
        "http://[::1",
        "http://127.0.0.1:99999",
    ],
)
def test_a_websocket_from_a_foreign_origin_is_refused_before_upgrade(running, origin):
    port = running.server.port
    before = _rejected(running, "origin")
    ws = RawWebSocket(port, headers={"Origin": origin.format(port=port, other=port + 1)})
    try:
        assert ws.status == 403, origin
        assert "upgrade" not in ws.headers.get("connection", "").lower()
    finally:
        ws.sock.close()
    assert _rejected(running, "origin") == before + 1


@pytest.mark.parametrize("origin", ["http://evil.example", "null"])
def test_cross_site_http_requests_are_refused(running, origin):
    status, body = raw_ws.get(running.server.port, "/api/stats", {"Origin": origin})
    assert status == 403 and b"origin" in body.lower()


@pytest.mark.parametrize(
    "origin", ["http://127.0.0.1:{port}", "http://localhost:{port}", "http://[::1]:{port}"]
)
def test_the_servers_own_page_may_open_the_socket(running, origin):
    port = running.server.port
    with RawWebSocket(port, headers={"Origin": origin.format(port=port)}) as ws:
        assert ws.status == 101
        assert ws.next_json("hello")["session"]


# -- malformed requests --------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    "path", ["/static/%00", "/static/app.js%00.png", "/static/a%0d%0aSet-Cookie:x=1", "/api/stats%00", "/%7f"]
)
def test_control_characters_in_the_path_are_a_400_never_a_500(running, path):
    status, _ = raw_ws.get(running.server.port, path)
    assert status == 400, (path, status)
    assert raw_ws.get(running.server.port, "/api/stats")[0] == 200


@pytest.mark.parametrize(
    "request_bytes",
    [
        b"\x16\x03\x01\x02\x00\x01\x00\x01\xfc\x03\x03" + bytes(64),
        b"GARBAGE\r\n\r\n",
        b"GET / HTTP/9.9\r\n\r\n",
        b"GET /\x00 HTTP/1.1\r\nHost: 127.0.0.1\r\n\r\n",
        b"GET / HTTP/1.1\r\nHost: 127.0.0.1\r\nContent-Length: -5\r\n\r\n",
    ],
)
def test_garbage_requests_get_a_400_and_the_server_stays_up(running, request_bytes):
    status, _ = raw_ws.raw_http(running.server.port, request_bytes)
    assert status in (400, 505), status  # 505: HTTP version not supported
    assert raw_ws.get(running.server.port, "/api/stats")[0] == 200


@pytest.mark.parametrize(
    "path", ["/static/" + "a" * 300, "/static/" + "a/" * 2000, "/static/" + "%2e%2e/" * 500 + "etc/passwd"]
)
def test_over_long_names_are_not_found_never_a_500(running, path):
    status, _ = raw_ws.get(running.server.port, path)
    assert status in (404, 400), (path[:40], status)


@pytest.mark.parametrize(
    "extra", [{"X-Pad": "a" * 20000}, {f"X-{i}": "a" for i in range(300)}, {"Cookie": "c=" + "x" * 20000}]
)
def test_oversized_requests_are_a_400_and_logged_in_one_line(running, extra):
    """aiohttp answers these 400 itself and would log a traceback: the server makes it one line (and counts it)."""
    before = _rejected(running, "malformed")
    status, _ = raw_ws.get(running.server.port, "/api/stats", extra)
    assert status == 400
    assert _wait(lambda: _rejected(running, "malformed") == before + 1)
    assert raw_ws.get(running.server.port, "/api/stats")[0] == 200


def test_at_most_max_pages_at_once_and_room_again_when_one_leaves():
    from teleview.console.server import MAX_PAGES

    with _immersive() as r:
        pages = [RawWebSocket(r.server.port) for _ in range(MAX_PAGES)]
        try:
            assert all(p.status == 101 for p in pages)
            extra = RawWebSocket(r.server.port)
            assert extra.status == 503
            extra.sock.close()
            pages.pop().close()
            assert _wait(lambda: len(r.server.clients) < MAX_PAGES)
            again = RawWebSocket(r.server.port)
            assert again.status == 101
            pages.append(again)
        finally:
            for p in pages:
                p.sock.close()


@pytest.mark.parametrize(
    "path",
    [
        "/static/../server.py",
        "/static/..%2f..%2fimmersive%2fremote.py",
        "/static/%2e%2e/immersive_app.py",
        "/static/immersive/../../server.py",
        "/static/vendor/../../../pyproject.toml",
        "/static/%2e%2e%2f%2e%2e%2fpyproject.toml",
    ],
)
def test_traversal_reaches_the_servers_check_and_gets_404(running, path):
    status, body = raw_ws.get(running.server.port, path)  # sent as written: no client normalises it away
    assert status == 404, (path, status)
    assert b"import" not in body


# -- messages ------------------------------------------------------------------------------------------------------
HOSTILE_MESSAGES = {
    "nested_2kB": "[" * 1000 + "]" * 1000,
    "nested_object": '{"type":"ping","client_ms":' + '{"a":' * 500 + "1" + "}" * 500 + "}",
    "digits_4000": '{"type":"ping","client_ms":' + "9" * 4000 + "}",
    "float_digits": '{"type":"ping","client_ms":1.' + "5" * 300 + "}",
    "exponent": '{"type":"ping","client_ms":1e999999999999999999999999999999999}',
    "duplicate_type": '{"type":"ping","type":"take_control","client_ms":1}',
    "not_json": "{type: ping}",
    "huge_string": '{"type":"ping","client_ms":"' + "x" * 7000 + '"}',
    "array": "[1,2,3]",
    "type_list": '{"type":["take_control"]}',
    "type_object": '{"type":{"a":1}}',
    "nan_ping": '{"type":"ping","client_ms":NaN}',
    "unicode_type": '{"type":"p\\u0000ing"}',
    "lone_surrogate": '{"type":"ping","client_ms":"\\ud800"}',
}


@pytest.mark.parametrize("name", sorted(HOSTILE_MESSAGES))
def test_hostile_messages_are_rejected_counted_and_the_socket_stays_open(running, name):
    port = running.server.port
    with RawWebSocket(port) as ws:
        assert ws.next_json("hello")
        before = running.server.control_errors
        ws.send_text(HOSTILE_MESSAGES[name])
        err = ws.next_json("error")
        assert err is not None and err["message"], name
        assert len(err["message"]) < 300  # one line, not the message echoed back
        assert running.server.control_errors == before + 1
        ws.send_text(json.dumps({"type": "ping", "client_ms": 5.0}))
        assert ws.next_json("pong")["client_ms"] == 5.0  # the same socket still answers
    assert raw_ws.get(port, "/api/stats")[0] == 200


@pytest.mark.parametrize("frame", ["oversize", "bad_utf8", "binary"])
def test_oversized_or_broken_frames_are_counted(running, frame):
    port = running.server.port
    before = running.server.control_errors
    ws = RawWebSocket(port)
    assert ws.next_json("hello")
    if frame == "oversize":  # above the socket's limit: the server closes this socket (RFC 6455 1009)
        ws.send_text('{"type":"ping","client_ms":"' + "x" * 200_000 + '"}')
    elif frame == "bad_utf8":  # a text frame that is not UTF-8: closed (1007)
        ws.send_frame(1, b'{"type":"\xff\xfe"}')
    else:
        ws.send_frame(2, b"\x00\x01garbage")
    if frame == "binary":
        assert ws.next_json("error")["reason"] == "binary"
    else:
        deadline = time.monotonic() + 10
        while not ws.closed and time.monotonic() < deadline:
            ws.next_json("error", timeout_s=10)
        assert ws.closed
    ws.sock.close()
    deadline = time.monotonic() + 5
    while running.server.control_errors < before + 1 and time.monotonic() < deadline:
        time.sleep(0.05)
    assert running.server.control_errors == before + 1
    assert raw_ws.get(port, "/api/stats")[0] == 200


# -- sessions and control --------------------------------------------------------------------------------------
def _drive(ws, seq, throttle=1.0):
    ws.send_text(json.dumps({"type": "drive", "seq": seq, "throttle": throttle, "steer": 0.0}))


def _wait(predicate, timeout_s=10.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(0.05)
    return False


def test_immersive_one_page_in_control_take_over_and_reload():
    with _immersive() as r:
        task, port = r.server.task, r.server.port
        a = RawWebSocket(port)
        hello_a = a.next_json("hello")
        assert hello_a["control"] == {"you": True, "held": True}
        b = RawWebSocket(port)
        hello_b = b.next_json("hello")
        assert hello_b["control"] == {"you": False, "held": True}
        assert hello_a["session"] != hello_b["session"]
        # the watching page cannot drive: rejected, counted, the vehicle stays put
        x0 = task.state.x_m
        for seq in range(1, 6):
            _drive(b, seq)
            assert b.next_json("error")["reason"] == "not_in_control"
        assert r.server.rejected["not_in_control"] == 5
        time.sleep(0.3)
        assert task.state.x_m == x0
        # the page in control drives; one huge sequence number locks out only its own older numbers
        _drive(a, 2**53 - 1)
        assert _wait(lambda: task.state.x_m > x0 + 0.05)
        # B takes over explicitly; A is told; B starts at 1 and drives; A is now rejected
        b.send_text('{"type":"take_control"}')
        assert b.next_json("control")["you"] is True
        told = a.next_json("control")
        assert told == {"type": "control", "you": False, "held": True, "taken": True}
        time.sleep(0.7)  # the vehicle stopped at the take-over (and the dead-man)
        x1 = task.state.x_m
        for seq in range(1, 8):
            _drive(b, seq)
            time.sleep(0.05)
        assert _wait(lambda: task.state.x_m > x1 + 0.05)
        _drive(a, 2**53 - 1, 0.0)
        assert a.next_json("error")["reason"] == "not_in_control"
        # B reloads (closes, a new page opens): the new page gets control and drives from seq 1
        b.close()
        assert a.next_json("control") == {"type": "control", "you": False, "held": False, "taken": False}
        c = RawWebSocket(port)
        assert c.next_json("hello")["control"]["you"] is True
        time.sleep(0.7)
        x2 = task.state.x_m
        for seq in range(1, 8):
            _drive(c, seq)
            time.sleep(0.05)
        assert _wait(lambda: task.state.x_m > x2 + 0.05)
        assert task.stale_commands == 0
        a.close()
        c.close()


class _ToggleOnly:
    """A producer with one augmentation toggle and no views: what the server does with toggles, nothing else."""

    streams: dict = {}
    novel_views: dict = {}

    def __init__(self):
        self.augmentations = {"lidar_points": True}

    def set_augmentation(self, name, enabled):
        self.augmentations[name] = enabled

    def process(self, frames, scan):
        return {}, {}


def test_console_toggles_only_from_the_page_in_control():
    with _console(producer=_ToggleOnly()) as r:
        p = r.server.engine.producer
        name = next(iter(p.augmentations))
        first = p.augmentations[name]
        a = RawWebSocket(r.server.port)
        assert a.next_json("hello")["control"]["you"] is True
        b = RawWebSocket(r.server.port)
        assert b.next_json("hello")["control"]["you"] is False
        b.send_text(json.dumps({"type": "toggle", "augmentation": name, "enabled": not first}))
        assert b.next_json("error")["reason"] == "not_in_control"
        assert p.augmentations[name] == first
        # pings and latency reports are not control: a watching page may send them
        b.send_text(json.dumps({"type": "ping", "client_ms": 1.0}))
        assert b.next_json("pong")
        b.send_text('{"type":"take_control"}')
        assert b.next_json("control")["you"] is True
        assert a.next_json("control")["taken"] is True
        b.send_text(json.dumps({"type": "toggle", "augmentation": name, "enabled": not first}))
        assert _wait(lambda: p.augmentations[name] == (not first))
        snap = r.server.snapshot()
        assert snap["rejected"]["not_in_control"] == 1 and snap["controlled"] is True
        a.close()
        b.close()


def test_the_console_command_refuses_foreign_hosts_and_serves_the_allowed_one():
    """`teleview console` started as a user starts it: --allow-host reaches the server."""
    import re
    import subprocess
    import sys

    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleview.cli.main",
            "console",
            "--source",
            "gst:" + PATTERN,
            "--port",
            "0",
            "--allow-host",
            "console.site.example",
            "--duration",
            "60",
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
    )
    try:
        port = None
        deadline = time.monotonic() + 60
        while port is None and time.monotonic() < deadline:
            line = proc.stdout.readline()
            m = re.search(r"http://127\.0\.0\.1:(\d+)/", line)
            port = int(m.group(1)) if m else None
        assert port, "the console printed no URL"
        assert raw_ws.get(port, "/api/stats", {"Host": "console.site.example"})[0] == 200
        assert raw_ws.get(port, "/api/stats", {"Host": "evil.example"})[0] == 403
        ws = RawWebSocket(port, headers={"Origin": "http://evil.example"})
        assert ws.status == 403
        ws.sock.close()
    finally:
        proc.terminate()
        proc.wait(timeout=30)


@pytest.mark.parametrize("command", ["console", "immersive", "demo"])
def test_a_busy_port_is_one_line_and_leaves_nothing_running(command):
    """The port is taken (by this test): exit 2, one line naming the address, no traceback, no site process left
    behind (the demo checks the port before it starts its site)."""
    import socket
    import subprocess
    import sys

    import psutil

    with socket.socket() as taken:
        taken.bind(("127.0.0.1", 0))
        taken.listen()
        port = taken.getsockname()[1]
        proc = subprocess.run(
            [sys.executable, "-m", "teleview.cli.main", command, "--port", str(port), "--duration", "5"],
            capture_output=True,
            text=True,
            timeout=180,
        )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and f"127.0.0.1:{port}" in lines[0] and "--port" in lines[0], proc.stderr
    left = [p for p in psutil.process_iter(["cmdline"]) if "node site" in " ".join(p.info["cmdline"] or [])]
    assert not left


@pytest.mark.parametrize(
    "args,needle",
    [
        (["console", "--port", "70000"], "--port"),
        (["immersive", "--port", "-3"], "--port"),
        (["demo", "--port", "65536"], "--port"),
        (["console", "--duration", "nan"], "--duration"),
        (["demo", "--duration", "inf"], "--duration"),
        (["immersive", "--duration", "nan"], "--duration"),
        (["console", "--view-rate", "-5"], "--view-rate"),
        (["console", "--host", "no-such-host.invalid", "--port", "0", "--duration", "1"], "cannot listen"),
    ],
)
def test_server_options_out_of_range_are_one_line(args, needle):
    import subprocess
    import sys

    proc = subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", *args], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2, proc.stderr
    lines = proc.stderr.strip().splitlines()
    assert len(lines) == 1 and needle in lines[0] and "Traceback" not in proc.stderr, proc.stderr


def test_any_text_is_a_control_message_or_a_control_error():
    """Property (hypothesis): whatever text a page sends, each parser returns a validated message or raises its own
    error class; never anything else (a RecursionError, a ValueError from int(), a KeyError...)."""
    from hypothesis import given, settings
    from hypothesis import strategies as st

    from teleview.console.protocol import ControlError, parse_ack, parse_control
    from teleview.immersive.control import TaskControlError, parse_task_control

    scalars = st.none() | st.booleans() | st.integers() | st.floats() | st.text(max_size=20)
    values = st.recursive(
        scalars,
        lambda inner: st.lists(inner, max_size=4) | st.dictionaries(st.text(max_size=8), inner, max_size=4),
        max_leaves=20,
    )
    types = st.sampled_from(
        [
            "toggle",
            "novel_pose",
            "ping",
            "latency_report",
            "take_control",
            "drive",
            "viewpoint",
            "augmentation",
            "presented",
            "study",
            "answers",
            "report",
            "ack",
        ]
    )
    messages = st.builds(
        lambda t, body: json.dumps({"type": t, **body}),
        types,
        st.dictionaries(st.text(max_size=12), values, max_size=5),
    )
    texts = messages | st.text(max_size=300) | st.binary(max_size=300).map(lambda b: b.decode("latin-1"))

    @settings(max_examples=600, deadline=None)
    @given(texts)
    def check(text):
        parse_ack(text)
        try:
            parse_control(text, {"lidar_points"}, {"novel_behind"})
        except ControlError as exc:
            assert len(str(exc)) < 400
        try:
            parse_task_control(text)
        except TaskControlError as exc:
            assert len(str(exc)) < 400

    check()


class _OneView:
    """A producer with one view (the camera as it is), to see what the pages' display widths do."""

    streams = {"view": (160, 120)}
    augmentations: dict = {}
    novel_views: dict = {}

    def process(self, frames, scan):
        f = next(iter(frames.values()))
        return {"view": f.image}, {}


def test_views_follow_the_widest_page_and_display_messages_are_checked():
    with _console(producer=_OneView()) as r:
        eng = r.server.engine
        a, b = RawWebSocket(r.server.port), RawWebSocket(r.server.port)
        a.next_json("hello")
        b.next_json("hello")
        b.send_text(
            json.dumps({"type": "display", "streams": {"view": 70, "cam_a": 40}})
        )  # a watching page may
        a.send_text(json.dumps({"type": "display", "streams": {"view": 100}}))
        assert _wait(lambda: eng._display_w.get("view") == 100)
        assert "cam_a" not in eng._display_w  # cameras are forwarded as they come, never rescaled
        assert _wait(lambda: eng.stats["view"].width == 100)  # encoded at the widest page's width
        a.close()
        assert _wait(lambda: eng._display_w.get("view") == 70)  # the wider page left
        for bad in ({"view": 10}, {"view": 1.5}, {"view": True}, {"view": "wide"}, [1]):
            b.send_text(json.dumps({"type": "display", "streams": bad}))
            assert b.next_json("error")["reason"] == "malformed"
        b.close()
        assert _wait(lambda: eng._display_w.get("view") is None)  # no page: full size
