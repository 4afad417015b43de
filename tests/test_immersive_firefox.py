"""The immersive page in Debian's Firefox ESR (WebDriver BiDi, tests/firefox_harness.py) against the real server,
engine, H.264 encoder and task: the desktop Gamepad API path that headless Chromium cannot exercise.

Firefox has a test service behind its real gamepad service: with ``dom.gamepad.test.enabled`` and the browser in
automation mode, ``navigator.requestGamepadServiceTest()`` returns a GamepadServiceTest whose ``addGamepad(id,
mapping, hand, numButtons, numAxes, numHaptics, numLightIndicator, numTouchEvents)``, ``newAxisMoveEvent(index,
axis, value)`` and ``removeGamepad(index)`` (each a Promise; Mozilla's dom/webidl/GamepadServiceTest.webidl) feed
a pad through Gecko's GamepadManager, so the page's ``navigator.getGamepads()`` and ``gamepadconnected`` see it as a
physical pad. Automation mode is ``xpc::IsInAutomation()``: the pref
``security.turn_off_all_security_so_that_viruses_can_take_over_this_computer`` (what Mozilla's own harnesses set)
together with ``MOZ_DISABLE_NONLOCAL_CONNECTIONS=1`` (the browser may reach loopback only); without them
``requestGamepadServiceTest()`` throws NS_ERROR_UNEXPECTED. Both apply to this test's throw-away profile only.

Oracles: the standard mapping (W3C Gamepad, "Standard Gamepad": axes[0] left stick x, right positive; axes[1]
left stick y, down positive) and the page's documented driving (stick up = forward, stick left = steer left); the
kinematic model's heading (0 = +x, counter-clockwise positive, z up) and top speed (VehicleParams.max_speed_m_s).

WebGL: headless Firefox on Linux creates a WebGL context only when it has an X display for GLX (without one:
"AllowWebgl2:false", or with webgl.force-enabled "tryNativeGL ... FEATURE_FAILURE_WEBGL_EXHAUSTED_DRIVERS"). The
tests give it one, a virtual framebuffer (Debian's ``xvfb``, Mesa llvmpipe), and run one test without it: the page's
no-WebGL fallback.
"""

from __future__ import annotations

import base64
import contextlib
import math
import re
import shutil
import subprocess
import time

import numpy as np
import pytest
from firefox_harness import FIREFOX, MISSING, firefox_page
from test_immersive_browser import VIEWPORT, RunningImmersive, _centroid, _magenta, expected_a1_pixels

from teleview.console.immersive_app import THREE_MODULE

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not THREE_MODULE.is_file(), reason="three.js not installed (make node)"),
]

GAMEPAD_PREFS = {
    "dom.gamepad.enabled": True,
    "dom.gamepad.test.enabled": True,
    # automation mode, which requestGamepadServiceTest() requires (with MOZ_DISABLE_NONLOCAL_CONNECTIONS=1)
    "security.turn_off_all_security_so_that_viruses_can_take_over_this_computer": True,
}
# W3C standard mapping: 17 buttons, 4 axes (left x, left y, right x, right y)
STANDARD_BUTTONS, STANDARD_AXES = 17, 4
LEFT_X, LEFT_Y = 0, 1


@contextlib.contextmanager
def _xvfb():
    """A virtual X display (``Xvfb -displayfd``: it picks a free number), stopped at the end."""
    exe = shutil.which("Xvfb")
    if exe is None:
        pytest.fail("Xvfb is not installed: run `make setup` (APT_PACKAGES installs Debian's xvfb)")
    proc = subprocess.Popen(
        [exe, "-displayfd", "1", "-screen", "0", "1600x900x24", "-nolisten", "tcp"],
        stdout=subprocess.PIPE,
        stderr=subprocess.DEVNULL,
    )
    try:
        number = proc.stdout.readline().decode().strip()
        if not number.isdigit():
            pytest.fail(f"Xvfb did not report a display (exit {proc.poll()})")
        yield f":{number}"
    finally:
        proc.terminate()
        proc.wait(timeout=10)


@contextlib.contextmanager
def _firefox(display: str | None, prefs: dict):
    """Headless Firefox with ``prefs``, automation mode, and an X display for WebGL (none: no WebGL)."""
    if FIREFOX is None:
        pytest.fail(MISSING)
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("MOZ_DISABLE_NONLOCAL_CONNECTIONS", "1")  # inherited by firefox: loopback only
        if display is None:
            mp.delenv("DISPLAY", raising=False)
        else:
            mp.setenv("DISPLAY", display)
        with firefox_page(VIEWPORT, prefs) as page:
            assert re.search(r"Firefox/\d+", page.evaluate("navigator.userAgent"))
            yield page


@pytest.fixture(scope="module")
def firefox():
    """One Firefox with WebGL (on Xvfb) and the gamepad test service, for the tests that navigate it."""
    with _xvfb() as display, _firefox(display, GAMEPAD_PREFS) as page:
        yield page


def _open(page, app):
    page.goto(app.url)
    page.wait_for("() => window.immersive && window.immersive.summary().presented > 3", timeout_s=30)
    assert page.evaluate("window.isSecureContext"), "WebCodecs and the Gamepad API need a secure context"


def _flat_canvas(page) -> np.ndarray:
    """The 2D-fallback preview's pixels (H, W, 3) uint8 RGB, read in the page."""

    w, h, data = page.evaluate(
        """() => { const c = document.getElementById('view');
                   const d = c.getContext('2d').getImageData(0, 0, c.width, c.height).data;
                   let s = ''; for (let i = 0; i < d.length; i += 4) s += String.fromCharCode(d[i], d[i + 1], d[i + 2]);
                   return [c.width, c.height, btoa(s)]; }"""
    )
    return np.frombuffer(base64.b64decode(data), np.uint8).reshape(h, w, 3)


def _canvas_shot(page) -> np.ndarray:
    """The #view canvas as shown, (H, W, 3) uint8 RGB: a viewport screenshot cropped to the canvas's CSS box."""
    import cv2

    png = page.screenshot()
    img = cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
    x, y, w, h, dpr = page.evaluate(
        "(() => { const r = document.getElementById('view').getBoundingClientRect();"
        " return [r.left, r.top, r.width, r.height, devicePixelRatio]; })()"
    )
    assert dpr == 1, dpr
    return img[round(y) : round(y) + math.floor(h), round(x) : round(x) + math.floor(w)]


def test_firefox_webgl_preview_a1_in_each_eye_where_the_target_projects(firefox, artifacts_dir):
    """The full 3D preview in Firefox (WebGL 2 on llvmpipe): the A1 ring in each eye of the side-by-side view where
    the target's 3D point projects through a pinhole with the page's display field of view (three.js
    PerspectiveCamera: f = (h / 2) / tan(vfov / 2)), the eyes differing by f B / Z; as test_immersive_browser.py."""
    page = firefox
    with RunningImmersive(width=320, height=180, rate_hz=15) as app:
        _open(page, app)
        page.wait_for("() => window.immersive.summary().anchors", timeout_s=10)
        s = page.evaluate("window.immersive.summary()")
        assert s["webgl"] is True, (s["webgl_error"], page.inner_text("#xr-status"))
        assert s["errors"] == 0 and s["unsupported"] is None, (s, page.console_messages[-5:])
        assert "No XR device" in page.inner_text("#xr-status")
        page.screenshot(path=artifacts_dir / "immersive_firefox.png")
        img = _canvas_shot(page)
        assert img.std() > 20, "preview blank"
        h, w = img.shape[:2]
        hw = w // 2
        vp, point, f, expected = expected_a1_pixels(app, h, hw)
        mask = _magenta(img)
        got = {}
        for eye, x0 in (("left", 0), ("right", hw)):
            assert mask[:, x0 : x0 + hw].sum() > 30, f"A1 ring not drawn in the {eye} eye"
            got[eye] = _centroid(mask[:, x0 : x0 + hw])
            np.testing.assert_allclose(got[eye], expected[eye], atol=1.5)
        z = vp.right.camera_from_world[2, :3] @ point + vp.right.camera_from_world[2, 3]
        assert got["left"][0] - got["right"][0] == pytest.approx(f * vp.baseline_m / z, abs=1.0)


def test_firefox_without_webgl_says_why_and_shows_the_stereo_flat(artifacts_dir):
    """No X display: headless Firefox creates no WebGL context. The page used to stop at a module-level exception
    (blank, no connection, no driving); it must say why, show the stereo video flat with A1 at the target, and drive."""
    with RunningImmersive(width=256, height=144, rate_hz=15) as app, _firefox(None, {}) as page:
        _open(page, app)
        s = page.evaluate("window.immersive.summary()")
        assert s["webgl"] is False and s["webgl_error"], s
        assert s["errors"] == 0 and s["unsupported"] is None, (s, page.console_messages[-5:])
        status = page.inner_text("#xr-status")
        assert status.startswith("WebGL unavailable") and "Firefox" in status, status
        page.screenshot(path=artifacts_dir / "immersive_firefox_no_webgl.png")
        img = _flat_canvas(page)
        assert img.std() > 20, "flat preview blank"  # the arena's tiles and sky
        # A1 ringed, in each eye's half, where the target's 3D point projects through that eye's camera model,
        # mapped by the letterbox that fits the 2W x H stereo frame in the canvas
        task = app.server.task
        vp = task.viewpoints["overhead"]
        point = task.targets[task.run.active] + [0, 0, 0.3 + 0.12]
        hc, wc = img.shape[:2]
        k = min(wc / (2 * 256), hc / 144)
        x0, y0 = (wc - 2 * 256 * k) / 2, (hc - 144 * k) / 2
        yy, xx = np.nonzero(_magenta(img))
        for i, cam in enumerate((vp.left, vp.right)):
            u, v = cam.project(point[None])[0][0]  # pixel (0, 0) = centre of the top-left pixel
            cx, cy, r = x0 + (i * 256 + u + 0.5) * k, y0 + (v + 0.5) * k, 8 * k
            near = np.hypot(xx - cx, yy - cy)
            ring = near < r + 3
            assert ring.sum() > 20, f"no A1 ring in eye {i} at ({cx:.0f}, {cy:.0f})"
            assert np.median(near[ring]) == pytest.approx(r, abs=2.0)
        # and it drives: a key press moves the vehicle forward
        page.send(
            "input.performActions",
            {
                "context": page.context,
                "actions": [{"type": "key", "id": "kb", "actions": [{"type": "keyDown", "value": "w"}]}],
            },
        )
        time.sleep(0.6)
        page.send("input.releaseActions", {"context": page.context})
        assert _wait_stopped(task) and task.state.x_m > 0.1, task.state


def _gamepad(page, js: str, *args):
    """Run ``js`` (a function of the GamepadServiceTest and args) in the page; awaited, with a 5 s limit."""
    return page.evaluate(
        """(body, ...args) => { const t = window.__gpt || (window.__gpt = navigator.requestGamepadServiceTest());
             const run = new Function('t', '...args', `return (${body})(t, ...args);`);
             return Promise.race([run(t, ...args),
                                  new Promise((_, no) => setTimeout(() => no(new Error('gamepad service: no reply in 5 s')), 5000))]); }""",
        js,
        *args,
    )


def _axes(page, index: int, x: float, y: float):
    _gamepad(
        page,
        "async (t, i, ax, x, ay, y) => { await t.newAxisMoveEvent(i, ax, x); await t.newAxisMoveEvent(i, ay, y); }",
        index,
        LEFT_X,
        x,
        LEFT_Y,
        y,
    )


def _wait_stopped(task, timeout_s=2.0):
    deadline = time.monotonic() + timeout_s
    while task.state.speed_m_s != 0.0 and time.monotonic() < deadline:
        time.sleep(0.02)
    return task.state.speed_m_s == 0.0


def test_firefox_gamepad_left_stick_drives_turns_and_release_stops(firefox):
    page = firefox
    with RunningImmersive(width=256, height=144, rate_hz=15) as app:
        _open(page, app)
        task = app.server.task
        assert (task.state.x_m, task.state.y_m, task.state.heading_rad) == (0.0, 0.0, 0.0)
        page.evaluate(
            "() => { window.__connected = []; window.addEventListener('gamepadconnected', (e) =>"
            " window.__connected.push([e.gamepad.index, e.gamepad.id, e.gamepad.mapping])); }"
        )
        index = _gamepad(
            page,
            "(t, id, nb, na) => t.addGamepad(id, t.standardMapping, t.noHand, nb, na, 0, 0, 0)",
            "teleview test pad",
            STANDARD_BUTTONS,
            STANDARD_AXES,
        )
        # like a physical pad, Firefox exposes it to the page only once it has been used (fingerprinting guard)
        assert page.evaluate("window.__connected") == []
        assert page.evaluate("[...navigator.getGamepads()].filter(p => p).length") == 0
        # left stick pushed fully up (axes[1] = -1): straight forward, heading 0 = +x
        t0 = time.monotonic()
        _axes(page, index, 0.0, -1.0)
        page.wait_for("() => window.__connected.length > 0", timeout_s=5)
        assert page.evaluate("window.__connected") == [[index, "teleview test pad", "standard"]]
        pads = page.evaluate(
            "[...navigator.getGamepads()].filter(p => p).map(p => [p.index, p.mapping, p.axes.length, p.buttons.length])"
        )
        assert pads == [[index, "standard", STANDARD_AXES, STANDARD_BUTTONS]]
        time.sleep(max(0.0, 1.0 - (time.monotonic() - t0)))
        assert task.state.speed_m_s == pytest.approx(task.params.max_speed_m_s), task.state
        _axes(page, index, 0.0, 0.0)  # released
        held = time.monotonic() - t0
        assert _wait_stopped(task), f"the vehicle kept moving after the stick was released: {task.state}"
        s = task.state
        assert 0.3 < s.x_m <= task.params.max_speed_m_s * (held + 0.15), (s, held)
        assert abs(s.y_m) < 1e-9 and abs(s.heading_rad) < 1e-9, s
        x_stopped = s.x_m
        time.sleep(0.3)
        assert task.state.x_m == x_stopped  # stays stopped: the page sends zero throttle

        # forward and stick left (axes[0] = -1): steer left, heading grows counter-clockwise, y grows
        _axes(page, index, -1.0, -1.0)
        time.sleep(0.5)
        _axes(page, index, 0.0, 0.0)
        assert _wait_stopped(task)
        left = task.state
        assert left.heading_rad > 0.2 and left.y_m > 0.01, left
        # forward and stick right (axes[0] = +1): heading falls again
        _axes(page, index, 1.0, -1.0)
        time.sleep(0.4)
        _axes(page, index, 0.0, 0.0)
        assert _wait_stopped(task)
        assert task.state.heading_rad < left.heading_rad - 0.2, (left, task.state)
        # inside the dead zone (0.12): no motion
        x_before = task.state.x_m
        _axes(page, index, 0.0, -0.08)
        time.sleep(0.4)
        assert task.state.x_m == x_before and task.state.speed_m_s == 0.0

        # a pad unplugged while the stick is held: the page drops it and the vehicle stops
        _axes(page, index, 0.0, -1.0)
        deadline = time.monotonic() + 2
        while task.state.speed_m_s == 0.0 and time.monotonic() < deadline:
            time.sleep(0.02)
        assert task.state.speed_m_s > 0
        _gamepad(page, "(t, i) => t.removeGamepad(i)", index)
        assert _wait_stopped(task), f"a removed pad kept driving: {task.state}"
        assert page.evaluate("[...navigator.getGamepads()].filter(p => p).length") == 0

        # the page measured control latency (input to the first presented frame showing the motion)
        page.wait_for("() => document.getElementById('control-latency').textContent !== '–'", timeout_s=5)
        readout = page.inner_text("#control-latency")
        assert re.fullmatch(r"\d+(\.\d+)?", readout) and 0 < float(readout) < 5000, readout
        lat = page.evaluate("window.immersive.summary().control_latency_ms")
        assert len(lat) >= 3 and all(0 < x < 5000 for x in lat), lat
        assert app.server.control_errors == 0


def test_firefox_without_h264_says_so_instead_of_remaking_decoders():
    """media.ffmpeg.enabled=false is Firefox without the system's libavcodec: no H.264 in WebCodecs. The page used to
    remake its decoder on every error; now it checks VideoDecoder.isConfigSupported at hello and says so."""
    with (
        RunningImmersive(width=192, height=108, rate_hz=15) as app,
        _firefox(None, {"media.ffmpeg.enabled": False}) as page,
    ):
        page.goto(app.url)
        codec = app.server._hello()["codec"]
        supported = page.evaluate(
            "async (c) => (await VideoDecoder.isConfigSupported({codec: c, optimizeForLatency: true})).supported",
            codec,
        )
        assert supported is False, "Firefox decodes H.264 without FFmpeg now: this case needs another trigger"
        page.wait_for("() => window.immersive && window.immersive.state.unsupported !== null", timeout_s=20)
        status = page.inner_text("#status")
        assert f"cannot decode {codec}" in status and "libavcodec" in status, status
        errors0 = page.evaluate("window.immersive.summary().errors")
        time.sleep(2.5)  # several key-frame intervals: no decoder is made again, so no new errors
        s = page.evaluate("window.immersive.summary()")
        assert s["errors"] == errors0 <= 2 and s["presented"] == 0, s
        assert page.inner_text("#status") == status  # a reconnect does not paint "live" over it
