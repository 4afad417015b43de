"""The live console page over time, in Debian's Chromium: every tile keeps updating, latency does not grow, and a
page too slow to take every frame stays bounded in latency because the server skips frames for it and says so.

The sim rig at 320 x 180 keeps these short on a two-core machine: cameras at 25 Hz, the derived views (augmented,
novel_*, depth) at the harness's 10 Hz. Latency is the page's own capture-to-glass measure
(``window.teleview.drain()``).
"""

from __future__ import annotations

import time

import pytest
from console_harness import (
    RunningConsole,
    browser_page,
    latency_trend,
    page_streams,
    wait_frames,
    watch_page,
)

from teleview.console import server as console_server
from teleview.console.producers import make_producer
from teleview.sim import SimConfig, SimSource

pytestmark = pytest.mark.slow

#: a tile may go this long without a new frame and still count as updating: the views come at 10 Hz, so this is
#: 15 frames missed in a row, and it is below the page's own 2 s stale mark
MAX_GAP_S = 1.5
#: the throttled page's CPU slowdown (CDP Emulation.setCPUThrottlingRate), raised step by step until the server
#: skips frames for it (the page is behind). Unloaded, this two-core machine's Chromium keeps up with the full
#: streams at 6-12 most of the time (a few skips); at 20-30 it falls well behind (it presents ~5-10 of the cameras'
#: 25 frames a second, the server skips 5-10 chunks a second for it), yet with flow control its latency stays a few
#: hundred ms. With another process taking a core, 12-15 is as much as 30 unloaded and 20-30 is too much: the page's
#: main thread then cannot even present what it takes (latency over a second). So the rate is the lowest that makes
#: this page fall behind on this machine now.
THROTTLE_STEPS = (12.0, 20.0, 30.0)
#: the control's rate: at 20-25 a page without any flow control sometimes still keeps up, at 30 it never did
#: (more load only makes it worse, so the control does not depend on the machine being quiet)
CONTROL_THROTTLE = 30.0


def _sim_source():
    cfg = SimConfig(seed=0).with_camera_size(320, 180).with_lidar(columns=256)
    return SimSource(cfg, realtime=True)


def _open(page, console, warm_s: float = 1.0) -> list[str]:
    """Load the console, wait until every stream presents frames, then ``warm_s`` more; the stream names."""
    page.goto(console.url)
    page.wait_for_selector(".tile canvas", timeout=30_000)
    streams = page_streams(page)
    for s in streams:
        wait_frames(page, s, 2)
    time.sleep(warm_s)
    return streams


def _derived(streams) -> set[str]:
    return {s for s in streams if s in ("augmented", "depth") or s.startswith("novel_")}


def _throttle(page, rates, settle_s: float = 1.0, measure_s: float = 2.0) -> float:
    """Throttle the page's CPU at each of ``rates`` in turn until it is behind: after ``settle_s``, over
    ``measure_s`` frames are skipped for it (by the server or by the page; 3 a second or more) and it presents
    camera A at under 20 of its 25 frames a second. The rate it stopped at (the last when none did)."""
    cdp = page.context.new_cdp_session(page)
    probe = """() => ({skips: (window.teleview.flow() || {skipped: 0}).skipped
                        + Object.values(window.teleview.summary()).reduce((n, v) => n + v.skipped, 0),
                       cam: window.teleview.drain().cam_a.length})"""
    for rate in rates:
        cdp.send("Emulation.setCPUThrottlingRate", {"rate": rate})
        time.sleep(settle_s)
        before = page.evaluate(probe)
        time.sleep(measure_s)
        after = page.evaluate(probe)
        if after["skips"] - before["skips"] >= 3 * measure_s and after["cam"] < 20 * measure_s:
            break
    return rate


class StoppingProducer:
    """The real producer, except that the streams in ``stopped`` get no more frames once named there (a view
    stage that silently stops producing one output)."""

    def __init__(self, inner):
        self.inner = inner
        self.stopped: set[str] = set()

    def __getattr__(self, name):
        return getattr(self.inner, name)

    def process(self, frames, scan):
        images, stage_ms = self.inner.process(frames, scan)
        return {k: v for k, v in images.items() if k not in self.stopped}, stage_ms


# -- 1. every tile keeps updating ----------------------------------------------------------------------------------
def test_every_tile_of_the_live_page_keeps_updating():
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        streams = _open(page, c)
        derived = _derived(streams)
        assert {"cam_a", "cam_b", "augmented", "depth"} <= set(streams), streams
        assert any(s.startswith("novel_") for s in streams), streams
        w = watch_page(page, 8.0)
        assert all(w.frames[s] for s in streams), {s: len(w.frames[s]) for s in streams}
        assert w.stalled(MAX_GAP_S) == {}, {s: w.largest_gap_s(s) for s in streams}
        assert not w.stale_seen, w.last
        assert not any(v["stale"] for v in w.last.values()), w.last
        # and at about their rates: cameras 25 Hz, views 10 Hz (half of that is a generous floor)
        for s in streams:
            floor = 4.0 if s in derived else 10.0
            assert len(w.frames[s]) / 8.0 > floor, (s, len(w.frames[s]))


def test_the_check_flags_exactly_the_tile_that_stops_and_the_page_marks_it_stale():
    """The control for the test above: one view stops (its producer no longer returns it); the same check names
    that stream and no other, and the page marks that tile, and only it, stale."""
    source = _sim_source()
    producer = StoppingProducer(make_producer(source.rig))
    with RunningConsole(source, producer=producer) as c, browser_page() as page:
        streams = _open(page, c)
        victim = next(s for s in streams if s.startswith("novel_"))
        producer.stopped.add(victim)
        w = watch_page(page, 8.0)
        assert set(w.stalled(MAX_GAP_S)) == {victim}, {s: w.largest_gap_s(s) for s in streams}
        assert w.largest_gap_s(victim) > 6.0
        assert w.stale_seen == {victim}, w.last
        assert page.locator(f'.tile.stale[data-stream="{victim}"]').count() == 1
        assert page.locator(".tile.stale").count() == 1


# -- 2. latency does not grow on a healthy page -------------------------------------------------------------------
#: Healthy numbers on this two-core machine: cameras ~12-15 ms, views ~135-140 ms (the view pipeline and its encoder
#: take ~100 ms of that), steady. The median bounds are ~10x and ~3.5x those: generous for a loaded machine, yet a
#: page that queued frames (a second of backlog at 25 Hz) is far past them.
HEALTHY_MEDIAN_MS = {"camera": 150.0, "view": 500.0}
#: A page that keeps up has stationary latency: the slope over 10 s is noise, about 1 ms/s for the views (~100
#: samples, spread ~20 ms) and less for the cameras. A page that falls behind by one frame a second grows by a frame
#: period a second, 40 ms/s at 25 Hz and 100 ms/s at 10 Hz; 5 ms/s is well above the noise, far below that.
HEALTHY_SLOPE_MS_S = 5.0


def test_latency_does_not_grow_on_a_healthy_page():
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        streams = _open(page, c, warm_s=2.0)
        derived = _derived(streams)
        w = watch_page(page, 10.0)
        trends = {s: latency_trend(w.frames[s]) for s in streams}
        shown = {s: (round(m), round(k, 2)) for s, (m, k) in trends.items()}
        print("median ms, slope ms/s:", shown)
        for s, (median, slope) in trends.items():
            assert median < HEALTHY_MEDIAN_MS["view" if s in derived else "camera"], shown
            assert abs(slope) < HEALTHY_SLOPE_MS_S, shown


# -- 3. a throttled page: flow control keeps its latency bounded and tells it that it is degraded -----------------
#: Measured on this two-core machine with flow control, throttled at 20-30 when quiet or 12-20 when loaded (other
#: processes at a load average up to 16, or one more process taking a core): medians ~60-500 ms (cameras) and
#: ~180-670 ms (views). Without flow control (the control below) the cameras' medians were 2.7-12 s over the same
#: window. 1 s sits between, clear of both.
THROTTLED_MEDIAN_MS = 1000.0
#: Noisier than a healthy page (skips to key frames come in bursts, and the throttle's onset settles): slopes of
#: -90 to +37 ms/s were measured with flow control. A page that queues what it cannot present grows by the share of
#: each second's frames it cannot show, hundreds of ms per s: the control's cameras grew 320-1000 ms/s. 100 ms/s sits
#: between (a steady page creeping at that rate would pass the median bound within the window anyway).
THROTTLED_SLOPE_MS_S = 100.0
#: The page skips on its own too: a stream whose decoder has more than 4 chunks queued waits for its next key frame
#: (static/app.js onChunk). Making decodeQueueSize read 0 turns that off, so that only the server's flow control is
#: left to keep the page's latency bounded.
NO_PAGE_SKIP = "Object.defineProperty(VideoDecoder.prototype, 'decodeQueueSize', { get() { return 0; } });"


def _watch_throttled(page, console, page_skip: bool, rates=THROTTLE_STEPS):
    """Open the console, throttle the page (see THROTTLE_STEPS), let it settle 1 s, watch it 10 s; (streams,
    watch, latency trends, frames a second, the trends rounded and the rate for messages)."""
    if not page_skip:
        page.add_init_script(NO_PAGE_SKIP)
    streams = _open(page, console)
    throttle = _throttle(page, rates)
    while True:
        time.sleep(1.0)
        w = watch_page(page, 10.0)
        higher = [r for r in rates if r > throttle]
        if w.skipped_in_window() >= 20 or not higher:
            break
        # behind only at the throttle's onset, it caught up over the window: throttle harder and watch again
        throttle = _throttle(page, higher)
    trends = {s: latency_trend(w.frames[s]) for s in streams}
    fps = {s: round(len(w.frames[s]) / 10.0, 1) for s in streams}
    shown = {s: (round(m), round(k, 1)) for s, (m, k) in trends.items()}
    shown["throttle"] = throttle
    print(
        "median ms, slope ms/s:", shown, "fps:", fps, "skipped:", w.skipped_in_window(), "flow:", w.flows[-1]
    )
    return streams, w, trends, fps, shown


@pytest.mark.parametrize("page_skip", [True, False], ids=["as_served", "server_flow_control_only"])
def test_a_throttled_page_stays_bounded_in_latency_and_is_told_it_is_degraded(page_skip):
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        streams, w, trends, fps, shown = _watch_throttled(page, c, page_skip)
        # it really cannot keep up: frames are skipped for it all along (2 a second or more; 30-100 in the 10 s were
        # measured, a page that keeps up has none or a few at startup)
        assert w.skipped_in_window() >= 20, (fps, w.flows[-1], w.last)
        # ... and it is told so, on the page
        assert w.degraded_seen(), w.flows
        assert w.banner_seen
        # yet every tile still updates, with bounded latency that does not grow
        assert all(w.frames[s] for s in streams), fps
        for median, slope in trends.values():
            assert median < THROTTLED_MEDIAN_MS, shown
            assert slope < THROTTLED_SLOPE_MS_S, shown


def test_without_flow_control_a_throttled_page_falls_ever_further_behind(monkeypatch):
    """The control for the test above (its server_flow_control_only case): the page throttled at CONTROL_THROTTLE
    (as much as the test above or more), the server's flow control off (the server runs in a thread of this process and reads these at each chunk: no backlog is
    ever too old or too large, and its per-page queue is unbounded, so nothing is skipped or dropped). The page is
    never told it is degraded, and its latency climbs past both of the bounds above."""
    monkeypatch.setattr(console_server, "BACKLOG_S", 1e9)
    monkeypatch.setattr(console_server, "KEY_BACKLOG_S", 1e9)
    monkeypatch.setattr(console_server.ConsoleServer, "backlog_s", 1e9)
    monkeypatch.setattr(console_server.ConsoleServer, "key_backlog_s", 1e9)
    monkeypatch.setattr(console_server, "BACKLOG_BYTES", 1 << 62)
    monkeypatch.setattr(console_server, "CLIENT_QUEUE", 0)
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        _, w, trends, _, shown = _watch_throttled(page, c, page_skip=False, rates=[CONTROL_THROTTLE])
        flows = [f for f in w.flows if f]
        assert flows and all(f["skipped"] == 0 and f["dropped"] == 0 for f in flows), flows[-1:]
        assert not w.degraded_seen() and not w.banner_seen
        for s in ("cam_a", "cam_b"):
            median, slope = trends[s]
            assert median > THROTTLED_MEDIAN_MS and slope > THROTTLED_SLOPE_MS_S, shown


# -- the moving machine --------------------------------------------------------------------------------------------
def test_the_page_says_where_the_ego_motion_comes_from_and_what_it_does():
    """A driving sim (2 m/s along the drift, inside it for half a minute): the page's health line names the pose
    stream and says the points are moved; the standing sim's page says nothing about ego-motion (its source has no
    pose stream)."""
    from teleview.sim import DriveConfig

    cfg = SimConfig(seed=0, drive=DriveConfig(segments=((0.0, 2.0, 0.0),)))
    source = SimSource(cfg.with_camera_size(320, 180).with_lidar(columns=256), realtime=True)
    with RunningConsole(source, producer=make_producer(source.rig, scan_thread=True, poses=source)) as c:
        with browser_page() as page:
            _open(page, c)
            page.wait_for_function(
                "document.getElementById('health').textContent.includes('ego-motion (sim truth): moving')",
                timeout=20_000,
            )
    with RunningConsole(_sim_source()) as c, browser_page() as page:
        _open(page, c)
        time.sleep(1.5)  # a few stats updates
        health = page.locator("#health").text_content()
        assert "lidar scans" in health and "ego-motion" not in health, health
