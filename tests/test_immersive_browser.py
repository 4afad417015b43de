"""The immersive page in a real browser (Debian's Chromium through Playwright, WebGL on SwiftShader, no XR device)
against the real server, engine, H.264 encoder and task.

Oracles: the target's ground-truth 3D point projected through a pinhole with the page's display field of view
(three.js PerspectiveCamera: f = (h / 2) / tan(vfov / 2) in both axes; the vfov the narrowest that holds the whole
camera image in the eye, computed here from the camera's intrinsics) gives where each eye's A1 ring must appear;
their difference is f * B / Z. The vehicle's motion is checked against the kinematic model's top speed."""

from __future__ import annotations

import math
import time
from pathlib import Path

import cv2
import numpy as np
import pytest
from console_harness import RunningServer, browser_page

from teleview.console.immersive_app import THREE_MODULE, make_immersive
from teleview.geometry import transform_points

pytestmark = [
    pytest.mark.slow,
    pytest.mark.skipif(not THREE_MODULE.is_file(), reason="three.js not installed (make node)"),
]

VIEWPORT = (960, 540)


class RunningImmersive(RunningServer):
    def __init__(self, **kw):
        super().__init__(make_immersive(port=0, **kw))


def _canvas(page) -> np.ndarray:
    png = page.locator("#view").screenshot()
    return cv2.cvtColor(cv2.imdecode(np.frombuffer(png, np.uint8), cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)


def _settle(page, frames: int = 2) -> None:
    """Wait for a few more presented video frames (and so rendered display frames)."""
    n = page.evaluate("window.immersive.summary().presented")
    page.wait_for_function(f"window.immersive.summary().presented > {n + frames}", timeout=20_000)


def _magenta(img: np.ndarray) -> np.ndarray:
    return (img[..., 0] > 200) & (img[..., 1] < 80) & (img[..., 2] > 200)


def _centroid(mask: np.ndarray) -> np.ndarray:
    v, u = np.nonzero(mask)
    return np.array([u.mean(), v.mean()])


def fitted_vfov_deg(cam, aspect: float) -> float:
    """The preview's field of view for an eye of ``aspect``: the narrowest that holds the camera's whole image
    (its outer pixel edges, here for a centred pinhole) in the eye."""
    tan_h = (cam.width / 2) / cam.fx
    tan_v = (cam.height / 2) / cam.fy
    return 2 * math.degrees(math.atan(max(tan_v, tan_h / aspect)))


def expected_a1_pixels(app, h: int, hw: int):
    """Where the A1 ring must be in each eye of a side-by-side preview (each eye ``hw`` x ``h`` px): the active
    target's ring point projected by that eye's overhead camera. (viewpoint, point, focal px, {eye: (x, y)})."""
    task = app.server.task
    vp = task.viewpoints["overhead"]
    point = task.targets[task.run.active] + [0, 0, 0.3 + 0.12]
    vfov = fitted_vfov_deg(vp.left, hw / h)
    f = (h / 2) / math.tan(math.radians(vfov) / 2)
    expected = {}
    for eye, cam in (("left", vp.left), ("right", vp.right)):
        x, y, z = transform_points(cam.camera_from_world, point[None])[0]
        expected[eye] = np.array([hw / 2 + f * x / z - 0.5, h / 2 + f * y / z - 0.5])
    return vp, point, f, expected


def test_preview_stereo_disparity_at_the_anchor_ar_modes_and_viewpoints(artifacts_dir):
    with RunningImmersive(width=320, height=180, rate_hz=15) as app, browser_page(VIEWPORT) as page:
        page.goto(app.url)
        page.wait_for_function(
            "window.immersive && window.immersive.summary().presented > 3 && window.immersive.summary().anchors",
            timeout=25_000,
        )
        # no XR device here: the page says so and shows the preview
        assert "No XR device" in page.inner_text("#xr-status")
        assert page.evaluate("window.immersive.summary().xr_supported") is False
        assert page.is_hidden("#enter-vr")
        a1 = _canvas(page)
        page.screenshot(path=str(artifacts_dir / "immersive_a1.png"))
        assert a1.std() > 20  # not blank: the arena's tiles and sky are there
        h, w = a1.shape[:2]
        hw = w // 2
        # A1: each eye's ring lies where the target's 3D point projects in that eye; they differ by f B / Z
        vp, point, f, expected = expected_a1_pixels(app, h, hw)
        s = page.evaluate("window.immersive.summary()")
        assert s["eye_vfov_deg"] == pytest.approx(fitted_vfov_deg(vp.left, s["eye_aspect"]), abs=0.05)
        mask = _magenta(a1)
        assert mask[:, :hw].sum() > 30 and mask[:, hw : 2 * hw].sum() > 30, "A1 ring not drawn in both eyes"
        got_l = _centroid(mask[:, :hw])
        got_r = _centroid(mask[:, hw : 2 * hw])
        np.testing.assert_allclose(got_l, expected["left"], atol=1.5)
        np.testing.assert_allclose(got_r, expected["right"], atol=1.5)
        z = transform_points(vp.left.camera_from_world, point[None])[0, 2]
        assert got_l[0] - got_r[0] == pytest.approx(f * vp.baseline_m / z, abs=1.0)
        assert got_l[1] == pytest.approx(got_r[1], abs=0.75)  # a parallel pair: no vertical disparity

        # switching the augmentation changes the picture (and only the AR: two frames of one mode agree)
        again = _canvas(page)
        same = (np.abs(again.astype(int) - a1.astype(int)).max(2) > 60).sum()
        shots = {"A1": a1}
        for aug in ("A2", "A3", "none"):
            page.select_option("#augmentation", aug)
            _settle(page)
            shots[aug] = _canvas(page)
            assert app.server.task.augmentation == aug
        for aug in ("A2", "A3", "none"):
            changed = (np.abs(shots[aug].astype(int) - a1.astype(int)).max(2) > 60).sum()
            assert changed > max(100, 5 * same), (
                f"{aug}: only {changed} pixels differ from A1 ({same} between A1s)"
            )
            assert _magenta(shots[aug]).sum() < 5  # the A1 ring is gone
        cv2.imwrite(str(artifacts_dir / "immersive_a2.png"), cv2.cvtColor(shots["A2"], cv2.COLOR_RGB2BGR))

        # switching the viewpoint: the server renders the ground pair and the page shows it on the ground spheres
        page.select_option("#viewpoint", "ground")
        page.wait_for_function("window.immersive.summary().viewpoint === 'ground'", timeout=15_000)
        _settle(page)
        ground = _canvas(page)
        assert app.server.task.viewpoint == "ground"
        assert (np.abs(ground.astype(int) - shots["none"].astype(int)).max(2) > 40).mean() > 0.2
        summary = page.evaluate("window.immersive.summary()")
        assert summary["errors"] == 0 and summary["rejected"] == 0
        assert summary["frame_ms"] is not None and summary["frame_ms"] > 0


def test_keys_drive_the_vehicle_and_the_page_measures_control_latency():
    with RunningImmersive(width=256, height=144, rate_hz=15) as app, browser_page(VIEWPORT) as page:
        page.goto(app.url)
        page.wait_for_function("window.immersive && window.immersive.summary().presented > 3", timeout=25_000)
        task = app.server.task
        assert task.state.x_m == 0.0
        before = _canvas(page)
        t0 = time.monotonic()
        page.keyboard.down("w")
        time.sleep(1.0)
        page.keyboard.up("w")
        held = time.monotonic() - t0
        time.sleep(0.3)
        s = task.state
        # forward (heading 0 = +x) at most top speed for the time the key was held, and clearly moving
        assert 0.15 < s.x_m <= task.params.max_speed_m_s * (held + 0.1)
        assert abs(s.y_m) < 1e-9 and abs(s.heading_rad) < 1e-9
        assert s.speed_m_s == 0.0  # released: the page sends zero throttle and the vehicle stops
        # W + A: forward and turning left (heading grows)
        page.keyboard.down("w")
        page.keyboard.down("a")
        time.sleep(0.6)
        page.keyboard.up("a")
        page.keyboard.up("w")
        time.sleep(0.3)
        assert task.state.heading_rad > 0.05 and task.state.y_m > 0
        _settle(page)
        after = _canvas(page)
        assert (np.abs(after.astype(int) - before.astype(int)).max(2) > 60).sum() > 100  # the vehicle moved
        summary = page.evaluate("window.immersive.summary()")
        lat = summary["control_latency_ms"]
        assert len(lat) >= 1 and all(0 < x < 5000 for x in lat), lat
        assert app.server.control_errors == 0
        assert page.inner_text("#control-latency") not in ("", "–")
        # the preview draws only what changed: with the video at 15 Hz and the display at its own rate, an idle
        # head draws one display frame per new video frame (software WebGL stays free between frames)
        d0 = page.evaluate("window.immersive.summary()")
        time.sleep(2.0)
        d1 = page.evaluate("window.immersive.summary()")
        shown = d1["display_frames"] - d0["display_frames"]
        drawn = d1["rendered"] - d0["rendered"]
        videos = d1["presented"] - d0["presented"]
        assert videos >= 10, (videos, shown, drawn)
        assert videos <= drawn <= videos + 2, (videos, drawn)
        assert drawn < shown, (drawn, shown)  # display frames without a new video frame were not drawn
        # with a WebXR runtime that reports immersive-vr (a stand-in: no headset here) the page offers Enter VR
        xr_page = page.context.new_page()
        xr_page.add_init_script(
            "Object.defineProperty(navigator, 'xr', { value: { isSessionSupported: async (m) => m === 'immersive-vr',"
            " requestSession: async () => { throw new Error('no headset in this test'); } } });"
        )
        xr_page.goto(app.url)
        xr_page.wait_for_selector("#enter-vr", state="visible", timeout=15_000)
        assert "XR headset available" in xr_page.inner_text("#xr-status")
        xr_page.click("#enter-vr")  # the session request fails: the page says why instead of breaking
        xr_page.wait_for_function("document.getElementById('xr-status').textContent.startsWith('XR failed')")
        xr_page.close()


def test_a_study_session_in_the_page_writes_its_rows(tmp_path):
    """`teleview qoe run` in the page: the SSQ form, an attempt (ended by its time limit), the ratings form; the
    rows land in the table as each step ends."""
    import pandas as pd

    from teleview.console.immersive_app import load_study_session
    from teleview.qoe.plan import load_study, make_plan

    study_path = Path(__file__).resolve().parent.parent / "examples" / "qoe" / "study.toml"
    plan = make_plan(load_study(study_path), 1)
    plan = plan[plan["trial"] <= 2]
    plan.to_csv(tmp_path / "plan.csv", index=False)
    out = tmp_path / "data.csv"
    session = load_study_session(study_path, tmp_path / "plan.csv", "P01", out, attempt_limit_s=5.0)
    with (
        RunningImmersive(width=192, height=108, rate_hz=10, session=session) as app,
        browser_page(VIEWPORT) as page,
    ):
        page.goto(app.url + "?scale=0.5")
        page.wait_for_selector("#study-form", timeout=25_000)
        assert "Symptoms (pre)" in page.inner_text("#study")
        page.click("#study button[type=submit]")  # nothing ticked: the page asks for every answer
        assert "please answer" in page.inner_text("#study-missing")
        for q in session.ssq_items:
            page.check(f'#study input[name="{q.name}"][value="0"]')
        page.click("#study button[type=submit]")
        page.wait_for_selector("#study-start", timeout=10_000)
        first = plan.iloc[0]
        assert f"Trial {first['trial']}" in page.inner_text("#study")
        page.click("#study-start")
        page.wait_for_selector("#study", state="hidden", timeout=10_000)
        assert (app.server.task.viewpoint, app.server.task.augmentation) == (
            first["viewpoint"],
            first["augmentation"],
        )
        page.keyboard.down("w")
        time.sleep(1.0)
        page.keyboard.up("w")
        page.wait_for_selector("#study-form", timeout=15_000)  # the 5 s limit ended the attempt
        rows = pd.read_csv(out)
        assert list(rows["measure"][:16]) == [f"ssq.{q.name}" for q in session.ssq_items]
        assert rows["measure"].iloc[16] == "targets_reached" and int(rows["trial"].iloc[16]) == 1
        for i, q in enumerate(session.ratings):
            page.check(f'#study input[name="{q.name}"][value="{1 + i}"]')
        page.click("#study button[type=submit]")
        page.wait_for_selector("#study-start", timeout=10_000)  # the next trial's attempt
        rows = pd.read_csv(out)
        got = rows[rows["trial"] == 1].set_index("measure")["value"]
        assert [got[q.name] for q in session.ratings] == [1 + i for i in range(len(session.ratings))]
        assert app.server.control_errors == 0


def test_two_pages_one_in_control_and_an_explicit_take_over_the_other_page_sees():
    """Two real pages: the second watches (its banner says so, its keys drive nothing) until it takes control;
    then the first page shows that control was taken, and the second page's keys drive the vehicle."""
    with RunningImmersive(width=160, height=90, rate_hz=15) as app, browser_page(VIEWPORT) as first:
        task = app.server.task
        first.goto(app.base + "/")
        first.wait_for_function(
            "window.immersive.summary().control && window.immersive.summary().control.you"
        )
        second = first.context.new_page()
        second.goto(app.base + "/")
        second.wait_for_function(
            "window.immersive.summary().control !== undefined && window.immersive.summary().control !== null"
        )
        assert second.locator("#control").is_visible()
        assert "Another page is in control" in second.locator("#control-text").inner_text()
        assert not first.locator("#control").is_visible()
        assert second.locator("#viewpoint").is_disabled()
        x0 = task.state.x_m
        second.keyboard.down("w")
        time.sleep(0.8)
        second.keyboard.up("w")
        assert task.state.x_m == x0  # the watching page sent nothing that moved the vehicle
        assert app.server.task.stale_commands == 0
        # its keys were not even sent (the page knows it watches): nothing rejected
        assert app.server.snapshot()["rejected"].get("not_in_control", 0) == 0, app.server.last_error
        second.click("#take-control")
        first.wait_for_function("window.immersive.summary().control.you === false", timeout=10_000)
        assert first.locator("#control").is_visible()
        assert "took control" in first.locator("#control-text").inner_text()
        second.wait_for_function("window.immersive.summary().control.you === true", timeout=10_000)
        assert not second.locator("#control").is_visible()
        second.bring_to_front()
        second.keyboard.down("w")
        deadline = time.monotonic() + 10
        while task.state.x_m <= x0 + 0.05 and time.monotonic() < deadline:
            time.sleep(0.05)
        second.keyboard.up("w")
        assert task.state.x_m > x0 + 0.05
