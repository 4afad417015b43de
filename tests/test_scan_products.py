"""The per-scan half of the views (depth.scan_products, depth.scan_intake) and the stage runner, on their own.

Oracles: depth.project_scan + remove_pierce_through called directly on the same points (the products' sparse
depth), the view pipeline's own result (the products it consumes are the same objects), and plain counting."""

from __future__ import annotations

import dataclasses
import threading
import time

import numpy as np
import pytest

from teleview.depth import project_scan, remove_pierce_through
from teleview.depth.scan_intake import take_scan
from teleview.depth.scan_products import ScanContext, frame_depths, products_key, scan_products
from teleview.depth.stages import StageRunner, timed
from teleview.depth.temporal_filter import TemporalFilter
from teleview.views import PipelineConfig, ViewPipeline

ALL_ON = {"occluder": True, "pierce": True, "ground": True}


@pytest.fixture(scope="module")
def drift():
    sim = pytest.importorskip("teleview.sim")
    return sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(320, 180).with_lidar(columns=512))


@pytest.fixture(scope="module")
def ctx(drift):
    rig = drift.rig
    return ScanContext.for_rig(rig, "cam_a", rig.lidar(next(iter(rig.lidars))), depth_scale=0.5)


def test_runner_counts_and_flags_a_failing_job_and_keeps_the_rest():
    runner = StageRunner(threads=2)
    seen = set()

    def ok(x):
        seen.add(threading.current_thread().name)
        time.sleep(0.05)  # both jobs in flight at once: two threads
        return x * 2

    def bad():
        raise ValueError("no points")

    flags: list[str] = []
    out = runner.many("project", flags, {"a": (ok, (1,)), "b": (ok, (2,)), "c": (bad, ())})
    assert out == {"a": 2, "b": 4}
    assert runner.errors == {"project": 1}
    assert flags == ["project_failed: ValueError: no points"]
    assert len(seen) == 2
    assert runner.one("ground", flags, bad) is None and runner.errors["ground"] == 1
    serial = StageRunner(threads=1)
    names = set()
    serial.many("x", [], {k: (lambda: names.add(threading.current_thread().name), ()) for k in "ab"})
    assert names == {threading.current_thread().name}  # one thread: the caller's own


def test_timed_adds_to_the_stage():
    ms = {"novel": 1.0}
    with timed(ms, "novel"):
        time.sleep(0.02)
    with timed(ms, "occluder"):
        pass
    assert 19.0 < ms["novel"] < 500.0 and 0.0 <= ms["occluder"] < 50.0


def test_products_are_the_projected_and_cleaned_scan_and_frozen(drift, ctx):
    scan = drift.lidar_scan(0)
    frames = {c: drift.camera_frame(c, 0).image for c in drift.rig.cameras}
    p = scan_products(ctx, scan, StageRunner(2), ALL_ON, guides=frames)
    with pytest.raises(dataclasses.FrozenInstanceError):
        p.sparse = {}
    assert p.key == products_key(scan, ALL_ON) != products_key(scan, {**ALL_ON, "pierce": False})
    assert p.mask_a is not None and not p.mask_a.flags.writeable
    assert p.mask_a.shape == (drift.rig.camera("cam_a").height, drift.rig.camera("cam_a").width)
    assert set(p.completed) == set(drift.rig.cameras) and p.plane is not None
    assert p.flags == [] and p.counts["scan_points"] == scan.points.shape[0]
    # cam_b without the ground stage and the occluder: exactly projection then pierce-through removal
    bare = scan_products(ctx, scan, StageRunner(1), {"occluder": False, "pierce": True, "ground": False})
    proj = project_scan(scan.points, ctx.depth_cams["cam_b"], ctx.camera_from_lidar["cam_b"], scan.time_ns)
    oracle = remove_pierce_through(proj.depth, ctx.pierce["cam_b"]).depth
    np.testing.assert_array_equal(bare.sparse["cam_b"], oracle)
    assert bare.mask_a is None and bare.masks_small == {}
    # the completed depth is what frame_depths hands out for the frames until the next scan
    kept = {n: (p.key, dense) for n, (small, dense) in p.completed.items()}
    fresh = {n: small for n, (small, dense) in p.completed.items()}
    depths, smalls = frame_depths(ctx, StageRunner(1), p, frames, kept, fresh, False, [])
    for n in drift.rig.cameras:
        assert depths[n] is p.completed[n][1] and smalls[n] is p.completed[n][0]


def test_no_scan_is_flagged_and_empty(ctx):
    p = scan_products(ctx, None, StageRunner(1), ALL_ON)
    assert "no_scan" in p.flags and p.counts["scan_points"] == 0
    assert all(not d.any() for d in p.sparse.values()) and p.completed == {} and p.plane is None


def test_the_pipeline_consumes_the_products_it_made(drift):
    pipe = ViewPipeline(drift.rig, PipelineConfig(threads=1), warm_up=False)
    frames = {c: drift.camera_frame(c, 0) for c in drift.rig.cameras}
    res = pipe.process(frames, drift.lidar_scan(0))
    p = pipe.products
    assert p is not None and res.occluder_mask is p.mask_a
    assert res.depths["cam_b"] is p.completed["cam_b"][1]
    later = pipe.process({c: drift.camera_frame(c, 1) for c in drift.rig.cameras}, None)
    assert pipe.products is p and later.depths["cam_b"] is res.depths["cam_b"]  # kept until the next scan


class _Moving:
    """An ego-motion that says the machine drives at 2 m/s (a two-pose trajectory), or knows nothing yet."""

    source = "test"

    def __init__(self, known: bool):
        from teleview.motion import Trajectory

        self.known = known
        poses = np.stack([np.eye(4), np.eye(4)])
        poses[1, 0, 3] = 2.0
        self.trajectory = Trajectory(np.array([0, 10**9]), poses, "test") if known else None

    def add_scan(self, scan):
        return np.eye(4) if self.known else None


def test_take_scan_filters_a_standing_rig_and_passes_a_moving_one(drift):
    lidar = drift.rig.lidar(next(iter(drift.rig.lidars)))
    scan = drift.lidar_scan(0)
    filt = TemporalFilter.for_lidar(lidar)
    flags: list[str] = []
    got = take_scan(scan, filt, None, True, StageRunner(1), flags)
    assert got.scan is not scan and set(got.counts) >= {"filter_filled", "scan_invalid"} and got.trajectory is None
    moving = take_scan(scan, filt, _Moving(True), True, StageRunner(1), flags)
    assert moving.scan is scan and moving.counts == {"filter_bypassed_moving": 1}
    assert moving.trajectory is not None and flags == []
    unknown = take_scan(scan, filt, _Moving(False), True, StageRunner(1), flags)
    assert unknown.trajectory is None and unknown.scan is not scan  # standing assumed: filtered
    assert flags == ["ego_motion_unknown: test gives no motion at scan 0"]
    off = take_scan(scan, filt, None, False, StageRunner(1), [])
    assert off.scan is scan and off.counts == {}


def test_an_ego_motion_that_raises_is_counted_flagged_and_taken_as_unknown(drift):
    class _Broken:
        source = "broken"

        def add_scan(self, scan):
            raise RuntimeError("no fix")

    lidar = drift.rig.lidar(next(iter(drift.rig.lidars)))
    runner, flags = StageRunner(1), []
    got = take_scan(drift.lidar_scan(0), TemporalFilter.for_lidar(lidar), _Broken(), True, runner, flags)
    assert runner.errors == {"motion": 1} and got.trajectory is None
    assert flags == ["motion_failed: RuntimeError: no fix", "ego_motion_unknown: broken gives no motion at scan 0"]
