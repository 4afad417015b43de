"""The immersive page in an emulated WebXR headset: Meta's Immersive Web Emulation Runtime (IWER, npm ``iwer``, a
dev dependency loaded only here, as an init script before the page) stands in for the browser's WebXR device, in
Debian's Chromium (Playwright, WebGL on SwiftShader) against the real server, engine, encoder and task.

Oracles (independent of the page's code): IWER draws a stereo session into the two halves of the canvas with a
symmetric perspective of vertical field of view ``fovy`` (the test sets it), so each eye's pixel is
(W / 4 + f x / z - 0.5, H / 2 + f y / z - 0.5) with f = (H / 2) / tan(fovy / 2), the eyes ``ipd`` apart along the
head's x axis. With the head at the session's start pose (which the page puts at the cameras' home pose) and
ipd = the camera baseline, each eye sits at its camera's centre, so the A1 ring must appear where the target's 3D
point projects from that camera; with the head turned by a yaw, where that direction lands in the turned view (the
spheres keep the cameras' orientation whatever the head does). The drive command from the emulated controller's
thumbstick is checked against the kinematic model (forward motion, no more than top speed)."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest
from console_harness import RunningServer, browser_page

from teleview.console.immersive_app import THREE_MODULE, make_immersive
from teleview.geometry import transform_points

IWER = THREE_MODULE.parents[2] / "iwer" / "build" / "iwer.min.js"

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not THREE_MODULE.is_file(), reason="three.js not installed (make node)"),
    pytest.mark.skipif(not IWER.is_file(), reason="iwer (WebXR emulator) not installed (make node)"),
]

VIEWPORT = (960, 540)
FOVY_RAD = math.pi / 2
BASELINE_M = 0.063


class RunningImmersive(RunningServer):
    def __init__(self, **kw):
        super().__init__(make_immersive(port=0, **kw))


def _emulator_script() -> str:
    return IWER.read_text() + (
        "\n;(() => { const d = new IWER.XRDevice(IWER.metaQuest3, "
        f"{{ stereoEnabled: true, ipd: {BASELINE_M}, fovy: {FOVY_RAD} }});"
        " d.installRuntime({ forceInstall: true, polyfillLayers: false }); window.__iwer = d; })();"
    )


def _screen(page) -> np.ndarray:
    png = page.screenshot()
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _magenta(img: np.ndarray) -> np.ndarray:
    return (img[..., 0] > 200) & (img[..., 1] < 80) & (img[..., 2] > 200)


def _centroid(mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


def _frames(page, n: int) -> None:
    k = page.evaluate("window.immersive.summary().rendered")
    page.wait_for_function(f"window.immersive.summary().rendered > {k + n}", timeout=20_000)


def _expected(cam, point, yaw_rad: float, eye_w: int, h: int) -> np.ndarray:
    """Pixel of ``point`` in an XR eye at ``cam``'s centre, its view turned from ``cam``'s orientation by a head
    yaw about the up axis (WebXR axes: y up, z back; a positive yaw turns left)."""
    f = (h / 2) / math.tan(FOVY_RAD / 2)
    c, s = math.cos(yaw_rad), math.sin(yaw_rad)
    rot_three = np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]])  # rotation about +y
    flip = np.diag([1.0, -1.0, -1.0])  # WebXR/three.js view axes <-> OpenCV camera axes
    view_from_cam = (flip @ rot_three @ flip).T
    x, y, z = view_from_cam @ transform_points(cam.camera_from_world, point[None])[0]
    return np.array([eye_w / 2 + f * x / z - 0.5, h / 2 + f * y / z - 0.5])


def test_webxr_session_in_an_emulated_headset_places_the_ar_per_eye_and_drives_by_thumbstick():
    with RunningImmersive(width=320, height=180, rate_hz=15) as app, browser_page(VIEWPORT) as page:
        page.add_init_script(script=_emulator_script())
        page.goto(app.url)
        page.wait_for_selector("#enter-vr", state="visible", timeout=25_000)
        assert "XR headset available" in page.inner_text("#xr-status")
        page.wait_for_function(
            "window.immersive.summary().presented > 3 && window.immersive.summary().anchors", timeout=25_000
        )
        page.click("#enter-vr")
        page.wait_for_function("window.immersive.state.xr === true", timeout=15_000)
        # in a session every display frame is drawn (head motion at the display's rate, not the video's)
        d0 = page.evaluate("window.immersive.summary()")
        time.sleep(1.5)
        d1 = page.evaluate("window.immersive.summary()")
        drawn, shown = d1["rendered"] - d0["rendered"], d1["display_frames"] - d0["display_frames"]
        assert shown > 10 and drawn >= shown - 1, (drawn, shown)

        task = app.server.task
        vp = task.viewpoints["overhead"]
        point = task.targets[task.run.active] + [0, 0, 0.3 + 0.12]
        for yaw in (0.0, 0.12):
            page.evaluate(f"window.__iwer.quaternion.set(0, {math.sin(yaw / 2)}, 0, {math.cos(yaw / 2)})")
            _frames(page, 3)
            img = _screen(page)
            h, w = img.shape[:2]
            assert (w, h) == VIEWPORT  # IWER puts the session's canvas over the whole window
            assert img.std() > 20
            hw = w // 2
            mask = _magenta(img)
            assert mask[:, :hw].sum() > 15 and mask[:, hw:].sum() > 15, f"yaw {yaw}: A1 ring not in both eyes"
            got_l, got_r = _centroid(mask[:, :hw]), _centroid(mask[:, hw:])
            want_l = _expected(vp.left, point, yaw, hw, h)
            want_r = _expected(vp.right, point, yaw, hw, h)
            np.testing.assert_allclose(got_l, want_l, atol=1.5, err_msg=f"left eye, yaw {yaw}")
            np.testing.assert_allclose(got_r, want_r, atol=1.5, err_msg=f"right eye, yaw {yaw}")
            if yaw == 0.0:
                z = transform_points(vp.left.camera_from_world, point[None])[0, 2]
                f = (h / 2) / math.tan(FOVY_RAD / 2)
                assert got_l[0] - got_r[0] == pytest.approx(f * BASELINE_M / z, abs=1.0)
                home = (got_l, got_r)
        # the head turned left: the ring moved right in both eyes (it stays on the target, not on the head)
        assert got_l[0] - home[0][0] > 10 and got_r[0] - home[1][0] > 10

        # the emulated right controller's thumbstick pushed forward drives the vehicle (xr-standard axes 2, 3)
        assert task.state.x_m == 0.0
        page.evaluate("window.__iwer.controllers.right.updateAxes('thumbstick', 0, -1)")
        t0 = time.monotonic()
        page.wait_for_function("window.immersive.state.command[0] === 1", timeout=10_000)
        time.sleep(0.8)
        page.evaluate("window.__iwer.controllers.right.updateAxes('thumbstick', 0, 0)")
        page.wait_for_function("window.immersive.state.command[0] === 0", timeout=10_000)
        held = time.monotonic() - t0
        time.sleep(0.3)
        s = task.state
        assert 0.1 < s.x_m <= task.params.max_speed_m_s * (held + 0.1), (s.x_m, held)
        assert abs(s.y_m) < 1e-9 and s.speed_m_s == 0.0
        summary = page.evaluate("window.immersive.summary()")
        assert summary["errors"] == 0 and summary["rejected"] == 0 and app.server.control_errors == 0
