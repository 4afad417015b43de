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
