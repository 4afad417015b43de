"""The view pipeline on a moving machine: each scan's points are moved to each camera frame's capture time by the
ego-motion before they are projected, and the temporal filter (built for a standing rig) lets a moving scan pass.

Oracle: the driving sim's exact depth of each camera at its frame's capture time (rendered from the machine's pose
at that instant) and its exact lidar ranges (no noise), so what remains after compensation is the pipeline's own
error; without the ego-motion the same points land where the machine was when the lidar measured them."""

from __future__ import annotations

import numpy as np
import pytest

from teleview.motion import EgoMotion
from teleview.sim import DriveConfig, MineDrift, SimConfig
from teleview.views import PipelineConfig, ViewPipeline


@pytest.fixture(scope="module")
def driving():
    """3 m/s turning at 6 deg/s; cameras 160x90 (depth at full size), a 256-column lidar; no boom, no movers."""
    cfg = SimConfig(seed=0, boom=None, movers=(), drive=DriveConfig(segments=((0.0, 3.0, 6.0),)))
    cfg = cfg.with_camera_size(160, 90).with_lidar(columns=256)
    drift = MineDrift(cfg)
    return drift


def _inputs(drift, scan_seq: int):
    """The exact scan ``scan_seq`` and each camera's frame captured 40 ms after its sweep ended (a camera that
    lags the lidar, as over a network)."""
    scan = drift.lidar_truth(scan_seq)
    t = int(scan.time_ns.max()) + 40_000_000
    frames = {}
    for name in drift.rig.cameras:
        img, _ = drift.render(name, t)
        from teleview.sensors import Frame

        frames[name] = Frame(img, name, t, scan_seq)
    return scan, frames, t


def _sparse_errors(drift, pipe, frames, scan, t):
    """Per camera: the relative depth error of every projected lidar pixel against the exact depth at ``t`` (the
    ground seeds, guesses from a plane where no point falls, are left out: they are not lidar points)."""
    pipe.enabled["ground"] = False
    pipe.process(frames, scan)
    out = {}
    for name in drift.rig.cameras:
        sparse = pipe.products.sparse[name]
        truth = drift.ground_truth(name, t).depth
        ok = (sparse > 0) & (truth > 0)
        out[name] = np.abs(sparse[ok] - truth[ok]) / truth[ok]
    return out


def test_points_moved_to_each_frames_time_land_on_the_true_depth(driving):
    cfg = PipelineConfig(depth_scale=1.0, novel_scale=0.25)
    times = np.arange(-5, 30) * 50_000_000
    before, after = [], []
    for seq in (3, 4):
        scan, frames, t = _inputs(driving, seq)
        plain = ViewPipeline(driving.rig, cfg, warm_up=False)
        moving = ViewPipeline(
            driving.rig, cfg, warm_up=False, ego=EgoMotion(poses=driving.pose_trajectory(times))
        )
        e0 = _sparse_errors(driving, plain, frames, scan, t)
        e1 = _sparse_errors(driving, moving, frames, scan, t)
        res = moving.process(frames, None)
        assert all(res.counts.get(f"{n}_motion_compensated") == 1 for n in driving.rig.cameras), res.counts
        for name in driving.rig.cameras:
            before.append(np.median(e0[name]))
            after.append(np.median(e1[name]))
            # a point's pixel against the truth at the pixel's centre leaves a little on slanted surfaces; the
            # machine's travel between the sweep and the frame (about 0.2 m) leaves far more
            share0, share1 = np.mean(e0[name] > 0.02), np.mean(e1[name] > 0.02)
            assert share1 < 0.12 and share0 > 0.4, (seq, name, share0, share1)
    assert max(after) < 0.01 and min(before) > 3 * max(after), (before, after)


def test_a_moving_scan_passes_the_temporal_filter_a_standing_one_does_not(driving):
    cfg = PipelineConfig(depth_scale=0.5, novel_scale=0.25)
    times = np.arange(-5, 30) * 50_000_000
    pipe = ViewPipeline(driving.rig, cfg, warm_up=False, ego=EgoMotion(poses=driving.pose_trajectory(times)))
    scan, frames, _ = _inputs(driving, 2)
    res = pipe.process(frames, scan)
    assert res.counts.get("filter_bypassed_moving") == 1
    standing = MineDrift(
        SimConfig(seed=0, boom=None, movers=()).with_camera_size(160, 90).with_lidar(columns=256)
    )
    still = ViewPipeline(
        standing.rig, cfg, warm_up=False, ego=EgoMotion(poses=standing.pose_trajectory(times))
    )
    res = still.process(
        {n: standing.camera_frame(n, 0) for n in standing.rig.cameras}, standing.lidar_scan(0)
    )
    assert "filter_bypassed_moving" not in res.counts and "filter_filled" in res.counts


def test_no_pose_for_a_scan_is_flagged_and_the_scan_is_used_as_it_is(driving):
    """A pose stream that ends before the scan: extrapolated from its last interval, so still compensated; one
    pose only (no motion known): flagged, and the points are projected as measured."""
    from teleview.motion import Trajectory

    cfg = PipelineConfig(depth_scale=0.5, novel_scale=0.25)
    scan, frames, _ = _inputs(driving, 3)
    one = Trajectory(np.array([0]), driving.world_from_rig(np.array([0])), "one pose")
    pipe = ViewPipeline(driving.rig, cfg, warm_up=False, ego=EgoMotion(poses=one))
    res = pipe.process(frames, scan)
    assert any(f.startswith("ego_motion_unknown") for f in res.flags), res.flags
    assert not any(k.endswith("_motion_compensated") for k in res.counts)
    assert res.depths  # the views go on


def test_the_console_moves_points_with_the_sources_pose_stream(driving):
    """The live console's producer on a driving sim source: the pose stream (the sim's exact poses at 100 Hz) goes
    to the pipeline that works on the scans, which moves each scan's points to the frames' time (oracle: the exact
    depth at that time, as above; without the pose stream the same points miss it), and the page is told the
    ego-motion's source and state. A standing sim has no pose stream and says nothing."""
    from teleview.console.view_producer import ViewPipelineProducer
    from teleview.sim import SimSource
    from teleview.sources import open_source

    src = SimSource(drift=driving)
    assert src.pose_stream == "sim truth"
    grid = src.poses_between(0, 35_000_000)
    np.testing.assert_array_equal(grid.times_ns, [10_000_000, 20_000_000, 30_000_000, 35_000_000])
    np.testing.assert_array_equal(grid.world_from_rig, driving.world_from_rig(grid.times_ns))
    cfg = PipelineConfig(depth_scale=1.0, novel_scale=0.25)
    errors = {}
    for label, poses in (("with", src), ("without", None)):
        prod = ViewPipelineProducer(driving.rig, cfg, poses=poses)
        prod.pipeline.enabled["ground"] = False
        scan, frames, t = _inputs(driving, 3)
        prod.process(frames, scan)
        truth = driving.ground_truth("cam_a", t).depth
        sparse = prod.pipeline.products.sparse["cam_a"]
        ok = (sparse > 0) & (truth > 0)
        errors[label] = float(np.median(np.abs(sparse[ok] - truth[ok]) / truth[ok]))
        if poses is not None:
            assert prod.motion == {"source": "sim truth", "state": "moving: points moved to each frame's time"}
        else:
            assert prod.motion is None
    assert errors["with"] < 0.01 and errors["without"] > 3 * errors["with"], errors
    assert open_source("sim:speed=3,turn=6").cfg.drive.segments == ((0.0, 3.0, 6.0),)
    assert open_source("sim").pose_stream is None
    from teleview.sources import SourceSpecError

    with pytest.raises(SourceSpecError, match="turn needs speed"):
        open_source("sim:turn=6")
    with pytest.raises(SourceSpecError, match=r"speed_m_s must be in \[0, 5\]"):
        open_source("sim:speed=9")


def test_a_driving_sim_source_ends_before_the_machine_leaves_the_drift():
    """3 m/s turning 6 deg/s meets the drift's wall after a few seconds: the source ends a sweep before (oracle:
    the scene's own inside test at the time it names, and just before it), so no sample is rendered from outside."""
    from teleview.sim import DriveConfig, SimSource

    src = SimSource(SimConfig(drive=DriveConfig(segments=((0.0, 3.0, 6.0),))).with_camera_size(160, 90))
    leaves = src.drift.leaves_drift_ns()
    assert 2e9 < leaves < 6e9 and src.drive_ends_ns == leaves - 200_000_000
    centres = [src.drift.rig.camera(c).centre_in_world for c in src.drift.rig.cameras]
    before, at = (src.drift.world_from_rig(t) for t in (leaves - 100_000_000, leaves))
    assert all(src.drift.scene.inside(before[:3, :3] @ c + before[:3, 3]) for c in centres)
    lidar = src.drift.rig.lidar(next(iter(src.drift.rig.lidars))).rig_from_lidar[:3, 3]
    assert not all(src.drift.scene.inside(at[:3, :3] @ c + at[:3, 3]) for c in [*centres, lidar])
    last = max(s.capture_ns for s in src)  # every sample renders (none from outside the drift)
    assert last < src.drive_ends_ns and src.finished
    assert SimSource(SimConfig()).drive_ends_ns is None


def test_info_says_where_the_ego_motion_comes_from():
    """`teleview info` on a driving sim names its pose stream and when the drive ends; on the standing sim, none."""
    from typer.testing import CliRunner

    from teleview.cli.main import app

    moving = CliRunner().invoke(app, ["info", "sim:speed=3,width=160,height=90", "-n", "0"])
    assert moving.exit_code == 0, moving.output
    text = " ".join(moving.stdout.split())
    assert "ego-motion: the source's pose stream (sim truth, 100 Hz)" in text and "the drive ends after" in text
    standing = CliRunner().invoke(app, ["info", "sim:width=160,height=90", "-n", "0"])
    assert "ego-motion: none (the rig is taken as standing" in " ".join(standing.stdout.split())
