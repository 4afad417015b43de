"""The console in Debian's Firefox ESR, driven over WebDriver BiDi: the real server, encoders and simulator.

Mirrors test_console_browser.py (Chromium through Playwright): the page loads, every video advances, toggling
occluder removal changes the augmented view, the latency readout is a number, a screenshot is kept. Plus the
Firefox-specific fault: without the system's FFmpeg, Firefox's WebCodecs has no H.264, and the page must say so
instead of showing blank tiles and remaking decoders in a loop.
"""

from __future__ import annotations

import re
import time

import pytest
from console_harness import (
    RunningConsole,
    assert_every_stream_advances,
    canvas_digest,
    frames_shown,
    wait_frames,
)
from firefox_harness import FIREFOX, MISSING, firefox_page

from teleview.sim import SimConfig, SimSource

pytestmark = pytest.mark.slow

CODEC = "avc1.42E01F"  # what the server announces in its hello (server.py)


def _sim_source():
    cfg = SimConfig(seed=3).with_camera_size(320, 180).with_lidar(columns=256)
    return SimSource(cfg, realtime=True)


def _require_firefox():
    if FIREFOX is None:
        pytest.fail(MISSING)


@pytest.fixture(scope="module")
def firefox():
    """One headless Firefox for the tests that use default prefs (each navigates it to its own console)."""
    _require_firefox()
    with firefox_page() as page:
        ua = page.evaluate("navigator.userAgent")
        assert re.search(r"Firefox/\d+", ua), f"not Firefox: {ua}"
        yield page


def test_firefox_page_shows_every_stream_advancing_with_a_latency_readout(firefox, artifacts_dir):
    page = firefox
    with RunningConsole(_sim_source()) as c:
        page.goto(c.url)
        page.wait_for_selector(".tile canvas")
        assert page.evaluate("window.isSecureContext"), (
            "WebCodecs needs a secure context (http://127.0.0.1 is one)"
        )
        streams = page.evaluate("window.teleview.state.streams.map(s => s.info.name)")
        assert {"cam_a", "cam_b", "augmented", "depth"} <= set(streams), streams
        assert_every_stream_advances(page, streams)
        latency = page.inner_text("#latency")
        assert re.fullmatch(r"\d+(\.\d+)?", latency), latency
        assert float(latency) > 0
        assert page.inner_text("#status") == "live"
        png = page.screenshot(path=artifacts_dir / "console_firefox.png")
        assert (
            png[:8] == b"\x89PNG\r\n\x1a\n" and len(png) > 10_000
        )  # a real picture of the page, not a blank
        summary = page.evaluate("window.teleview.summary()")
        assert all(v["errors"] == 0 for v in summary.values()), (summary, page.console_messages[-5:])
        # the page reports its measured latency back; the server's stats carry it
        assert c.server.snapshot()["streams"][0]["latency_ms"] is not None


def test_firefox_toggling_an_augmentation_changes_its_view(firefox):
    page = firefox
    with RunningConsole(_sim_source()) as c:
        page.goto(c.url)
        page.wait_for_selector(".tile canvas")
        page.wait_for_selector("#toggle-occluder_removal")
        aug, view = "occluder_removal", "augmented"
        wait_frames(page, view, 3)
        assert c.engine.producer.augmentations[aug] is True
        page.set_checked(f"#toggle-{aug}", False)  # a real mouse click on the checkbox
        deadline = time.monotonic() + 10
        while c.engine.producer.augmentations[aug] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.engine.producer.augmentations[aug] is False
        wait_frames(page, view, frames_shown(page, view) + 3)
        off_image = c.engine.last_images[view].copy()
        off_digest = canvas_digest(page, view)
        page.set_checked(f"#toggle-{aug}", True)
        while not c.engine.producer.augmentations[aug] and time.monotonic() < deadline + 10:
            time.sleep(0.05)
        assert c.engine.producer.augmentations[aug] is True
        wait_frames(page, view, frames_shown(page, view) + 3)
        on_image = c.engine.last_images[view]
        changed = (abs(on_image.astype(int) - off_image.astype(int)).max(axis=2) > 40).mean()
        assert changed > 0.01, f"only {changed:.2%} of the {view} pixels changed when toggling {aug}"
        assert canvas_digest(page, view) != off_digest, "Firefox's augmented canvas did not change"


def test_firefox_without_h264_says_so_instead_of_blank_tiles():
    """media.ffmpeg.enabled=false is Firefox without the system's libavcodec: no H.264 in WebCodecs.

    Before the fix the page remade every decoder on each error (about 250 errors per stream per second, the
    status still "live", tiles blank); now it checks VideoDecoder.isConfigSupported and tells the user.
    """
    _require_firefox()
    with RunningConsole(_sim_source()) as c, firefox_page(prefs={"media.ffmpeg.enabled": False}) as page:
        page.goto(c.url)
        # the oracle: Firefox itself says it cannot decode the codec under this pref
        supported = page.evaluate(
            "async (c) => (await VideoDecoder.isConfigSupported({codec: c, optimizeForLatency: true})).supported",
            CODEC,
        )
        assert supported is False, (
            "Firefox decodes H.264 without FFmpeg now: this fault case needs another trigger"
        )
        page.wait_for("() => window.teleview.state.unsupported !== null", timeout_s=20)
        status = page.inner_text("#status")
        assert f"cannot decode {CODEC}" in status and "libavcodec" in status, status
        assert page.evaluate("document.querySelector('#status').className") == "status down"
        page.wait_for("() => window.teleview.state.streams.length > 0")
        errors0 = {k: v["errors"] for k, v in page.evaluate("window.teleview.summary()").items()}
        time.sleep(3)  # three key-frame intervals: no decoder is made again, so no new errors
        summary = page.evaluate("window.teleview.summary()")
        assert all(v["frames"] == 0 for v in summary.values()), summary
        assert {k: v["errors"] for k, v in summary.items()} == errors0, (errors0, summary)
        assert all(e <= 3 for e in errors0.values()), (
            errors0
        )  # at most the few decoders made before the check
        # the rest of the console still works: stats keep coming
        assert page.evaluate("window.teleview.state.stats !== null")


def test_firefox_dragging_a_novel_view_turns_it_and_the_wheel_moves_it(firefox):
    """Pointer capture and a non-passive wheel listener, in Firefox. Expected offsets from app.js's mapping:
    0.2 degree of yaw per pixel dragged right, 0.25 m back along rig x per wheel notch down (deltaY > 0)."""
    page = firefox
    with RunningConsole(_sim_source()) as c:
        page.goto(c.url)
        page.wait_for_selector(".tile.novel canvas")
        view = page.evaluate("document.querySelector('.tile.novel').dataset.stream")
        canvas = f'.tile[data-stream="{view}"] canvas'
        wait_frames(page, view, 3)
        before = c.engine.last_images[view].copy()
        page.drag(canvas, 100, 0)
        deadline = time.monotonic() + 10
        producer = c.engine.producer
        while producer.novel_views[view]["yaw_deg"] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        time.sleep(0.3)  # the page sends the pose at most every 50 ms: let the last one land
        pose = producer.novel_views[view]
        assert pose["yaw_deg"] == pytest.approx(20.0, abs=0.5), pose
        assert pose["pitch_deg"] == pytest.approx(0.0, abs=0.5), pose
        # a listener on window runs after the canvas's own: it sees whether the page cancelled the scroll
        page.evaluate(
            "() => window.addEventListener('wheel', (e) => { window.__wheel = e.defaultPrevented; })"
        )
        page.wheel(canvas, 100)
        while producer.novel_views[view]["x_m"] == 0 and time.monotonic() < deadline:
            time.sleep(0.05)
        assert producer.novel_views[view]["x_m"] == pytest.approx(-0.25), producer.novel_views[view]
        assert page.evaluate("window.__wheel") is True, "the wheel over a novel view must not scroll the page"
        wait_frames(page, view, frames_shown(page, view) + 3)
        after = c.engine.last_images[view]
        changed = (abs(after.astype(int) - before.astype(int)).max(axis=2) > 40).mean()
        assert changed > 0.05, f"only {changed:.2%} of {view} changed after turning it 20 degrees"
