"""The console in a real browser: Debian's Chromium driven by Playwright, the real server, encoders and simulator."""

from __future__ import annotations

import re
import time

import pytest
from console_harness import (
    RunningConsole,
    assert_every_stream_advances,
    browser_page,
    wait_frames,
)

from teleview.sim import SimConfig, SimSource

pytestmark = pytest.mark.slow


def _sim_source():
    cfg = SimConfig(seed=3).with_camera_size(320, 180).with_lidar(columns=256)
    return SimSource(cfg, realtime=True)


def test_page_shows_every_stream_advancing_with_a_latency_readout(artifacts_dir):
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        page.goto(c.url)
        page.wait_for_selector(".tile canvas", timeout=30_000)
        streams = page.evaluate("window.teleview.state.streams.map(s => s.info.name)")
        assert {"cam_a", "cam_b"} <= set(streams)
        assert_every_stream_advances(page, streams)
        latency = page.inner_text("#latency")
        assert re.fullmatch(r"\d+(\.\d+)?", latency), latency
        assert float(latency) > 0
        page.screenshot(path=str(artifacts_dir / "console.png"))
        summary = page.evaluate("window.teleview.summary()")
        assert all(v["errors"] == 0 for v in summary.values()), summary
        # the page reports its measured latency back; the server's stats carry it
        assert c.server.snapshot()["streams"][0]["latency_ms"] is not None


def test_frames_decoded_between_display_frames_each_get_their_own_and_at_most_two_wait():
    """Four frames of one stream decoded at once (a page that stalled): the two newest wait, one per display frame;
    the two older are closed unseen, so a page that falls behind shows the newest frames, not a growing queue."""
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        page.goto(c.url)
        page.wait_for_selector(".tile canvas", timeout=30_000)
        wait_frames(page, "cam_a", 2)
        out = page.evaluate(
            """async () => {
              const s = window.teleview.state.byName["cam_a"];
              const canvas = new OffscreenCanvas(16, 16);
              canvas.getContext("2d").fillRect(0, 0, 16, 16);
              const made = [];
              for (let i = 0; i < 4; i++) {
                const f = new VideoFrame(canvas, { timestamp: Date.now() * 1000 });
                made.push(f);
                window.teleview.decodedFrame("cam_a", f);
              }
              const waiting = s.ready.filter((f) => made.includes(f)).length;
              const closed = made.map((f) => f.format === null);
              const before = s.frames;
              const raf = () => new Promise((r) => requestAnimationFrame(r));
              await raf(); await raf(); await raf();
              return { waiting, closed, shown: s.frames - before };
            }"""
        )
    assert out["waiting"] == 2 and out["closed"] == [True, True, False, False], out
    assert out["shown"] >= 2, out


def test_toggling_an_augmentation_changes_its_view():
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        page.goto(c.url)
        page.wait_for_selector(".tile canvas", timeout=30_000)
        aug = "occluder_removal" if page.locator("#toggle-occluder_removal").count() else "lidar_points"
        view = "augmented" if aug == "occluder_removal" else "lidar_view"
        wait_frames(page, view, 3)
        assert c.engine.producer.augmentations[aug] is True
        page.uncheck(f"#toggle-{aug}")
        deadline = time.monotonic() + 10
        while c.engine.producer.augmentations[aug] and time.monotonic() < deadline:
            time.sleep(0.05)
        assert c.engine.producer.augmentations[aug] is False
        n = page.evaluate("(s) => window.teleview.summary()[s].frames", view)
        wait_frames(page, view, n + 3)
        off_image = c.engine.last_images[view].copy()
        page.check(f"#toggle-{aug}")
        while not c.engine.producer.augmentations[aug] and time.monotonic() < deadline + 10:
            time.sleep(0.05)
        n = page.evaluate("(s) => window.teleview.summary()[s].frames", view)
        wait_frames(page, view, n + 3)
        on_image = c.engine.last_images[view]
        changed = (abs(on_image.astype(int) - off_image.astype(int)).max(axis=2) > 40).mean()
        assert changed > 0.01, f"only {changed:.2%} of the {view} pixels changed when toggling {aug}"
