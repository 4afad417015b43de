"""The console's view producer with its scan thread (the live console): each scan's work runs beside the frames.
Oracle: the same producer without the thread (every view made from the newest scan, in the frame's own call)."""

from __future__ import annotations

import threading

import numpy as np
import pytest

from teleview.console.view_producer import ViewPipelineProducer

sim = pytest.importorskip("teleview.sim")
W, H = 320, 180


@pytest.fixture(scope="module")
def drift():
    return sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(W, H))


def _frames(drift, seq):
    return {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}


def test_once_the_scan_thread_is_done_the_views_are_the_synchronous_ones(drift):
    live = ViewPipelineProducer(drift.rig, scan_thread=True)
    offline = ViewPipelineProducer(drift.rig)
    try:
        for seq in range(8):
            frames = _frames(drift, seq)
            scan = drift.lidar_scan(seq // 2) if seq % 2 == 0 else None
            if scan is not None:
                live.process(frames, scan)
                assert live.wait_scans()
            got, stages = live.process(frames, None)
            want, _ = offline.process(frames, scan)
            assert got.keys() == want.keys() and "augmented" in got
            for k in want:
                np.testing.assert_array_equal(got[k], want[k], err_msg=f"frame {seq} stream {k}")
            assert "complete_ms" in stages  # the scan thread's stage times are reported with the frame's
    finally:
        live.close()


def test_a_frame_never_waits_for_a_scan_and_a_newer_scan_replaces_a_waiting_one(drift):
    live = ViewPipelineProducer(drift.rig, scan_thread=True)
    try:
        live.process(_frames(drift, 0), drift.lidar_scan(0))
        assert live.wait_scans()
        gate, worked = threading.Event(), []
        bg_process = live._bg.process

        def held(frames, scan):  # the scan thread is stuck on this scan until the test opens the gate
            worked.append(scan.seq)
            gate.wait(30)
            return bg_process(frames, scan)

        live._bg.process = held
        done = threading.Event()

        def frames_meanwhile():
            live.process(
                _frames(drift, 1), drift.lidar_scan(1)
            )  # taken by the scan thread, which then blocks
            for seq, scan in ((2, drift.lidar_scan(2)), (3, drift.lidar_scan(3)), (4, None)):
                out, _ = live.process(_frames(drift, seq), scan)
                assert "augmented" in out  # views from the last ready scan
            done.set()

        t = threading.Thread(target=frames_meanwhile, daemon=True)
        t.start()
        assert done.wait(60), "a frame waited for the scan thread"
        gate.set()
        assert live.wait_scans()
        assert worked == [1, 3]  # scan 2 waited, and scan 3 replaced it
        live.process(_frames(drift, 5), None)
        assert live.pipeline._scan.seq == 3  # the frames now use the newest scan
    finally:
        live.close()


def test_toggles_reach_the_scan_threads_pipeline(drift):
    live = ViewPipelineProducer(drift.rig, scan_thread=True)
    try:
        live.set_augmentation("pierce_removal", False)
        assert live.pipeline.enabled["pierce"] is False and live._bg.enabled["pierce"] is False
    finally:
        live.close()


def _psnr(a, b):
    mse = np.mean((a.astype(np.float64) - b.astype(np.float64)) ** 2)
    return 10 * np.log10(255.0**2 / mse)


@pytest.mark.parametrize("scan_thread", [False, True])
def test_views_from_half_size_frames_keep_the_depth_and_novel_resolution(scan_thread):
    """set_view_scale(0.5): the augmented view comes at half the camera's size, the depth and the novel views at
    their own; the oracle is the full-size producer on the same frames and scan (its augmented view shrunk by
    area, the same depth and novel views to within the guide's resampling), and back at 1.0 it is that producer
    again, exactly."""
    from teleview.console.engine import shrink

    drift = sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(640, 360))
    full = ViewPipelineProducer(drift.rig)
    live = ViewPipelineProducer(drift.rig, scan_thread=scan_thread)
    try:
        frames, scan = _frames(drift, 2), drift.lidar_scan(1)
        want, _ = full.process(frames, scan)
        live.set_view_scale(0.5)
        live.process(frames, scan)
        if scan_thread:
            assert live.wait_scans()
        got, _ = live.process(frames, None if scan_thread else scan)
        assert live.view_scale == 0.5 and live.streams["augmented"] == (320, 180)
        assert got["augmented"].shape == (180, 320, 3)
        assert _psnr(got["augmented"], shrink(want["augmented"], 320, 180)) > 30
        for k in ("depth", "novel_behind", "novel_between"):
            assert got[k].shape == want[k].shape, k
            assert _psnr(got[k], want[k]) > 30, k
        live.set_view_scale(1.0)
        live.process(frames, scan)
        if scan_thread:
            assert live.wait_scans()
        again, _ = live.process(frames, None if scan_thread else scan)
        for k in want:
            np.testing.assert_array_equal(again[k], want[k], err_msg=k)
        with pytest.raises(ValueError):
            live.set_view_scale(0)
    finally:
        live.close()


def test_the_console_asks_for_half_size_views_only_while_every_page_shows_them_small(drift):
    """ConsoleEngine.set_display_width: the augmented view shown at half camera A's width or less -> 0.5; wider,
    or a page that has not said, or a consumer of the full size (Foxglove) -> 1.0."""
    from teleview.console.engine import ConsoleEngine

    class _NoSource:
        rig = drift.rig

    prod = ViewPipelineProducer(drift.rig)
    eng = ConsoleEngine(_NoSource(), prod, on_chunk=lambda *_: None, encode=False)
    eng.set_display_width("augmented", W // 2)
    assert prod._want_scale == 0.5
    eng.set_display_width("augmented", W // 2 + 40)
    assert prod._want_scale == 1.0
    eng.set_display_width("augmented", 100)
    eng.always_full = True
    assert prod._want_scale == 1.0
    eng.always_full = False
    assert prod._want_scale == 0.5
    eng.set_display_width("augmented", None)
    assert prod._want_scale == 1.0


def test_after_a_change_of_scale_the_views_start_from_the_newest_scan(drift):
    """The pipelines made for the new scale take the newest scan again, so the first frame after the change
    already has its depth (without it: no scan, flag no_scan, no depth tile)."""
    prod = ViewPipelineProducer(drift.rig)
    prod.process(_frames(drift, 0), drift.lidar_scan(0))
    prod.set_view_scale(0.5)
    out, _ = prod.process(_frames(drift, 1), None)
    assert prod.view_scale == 0.5 and "depth" in out and out["depth"].any()
    assert not any(f.kind == "no_scan" for f in prod.last_flags), prod.last_flags
