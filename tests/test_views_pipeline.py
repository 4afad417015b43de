"""ViewPipeline: outputs, toggles, novel-view poses, warm-up, and bad input that must never raise in the loop."""

from __future__ import annotations

import numpy as np
import pytest

from teleview.geometry import look_at
from teleview.sensors import Frame, Scan
from teleview.views import STAGES, PipelineConfig, ViewPipeline

W, H = 320, 180


@pytest.fixture(scope="module")
def drift():
    sim = pytest.importorskip("teleview.sim")
    return sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(W, H).with_lidar(columns=512))


@pytest.fixture(scope="module")
def pipe(drift):
    return ViewPipeline(drift.rig, PipelineConfig())


def _frames(drift, seq):
    return {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}


def test_outputs_and_timing(drift, pipe):
    pipe.reset()
    res = pipe.process(_frames(drift, 0), drift.lidar_scan(0))
    assert res.flags == []
    assert res.augmented.shape == (H, W, 3) and res.augmented.dtype == np.uint8
    assert set(res.novel) == {"behind", "between"}
    for img in res.novel.values():
        assert img.shape == (H // 2, W // 2, 3)
    assert set(res.depths) == {"cam_a", "cam_b"}
    for d in res.depths.values():
        assert d.shape == (H // 2, W // 2) and d.dtype == np.float32 and (d > 0).mean() > 0.99
    assert set(STAGES) | {"depth", "total"} == set(res.stage_ms)
    assert res.stage_ms["total"] >= res.stage_ms["depth"] >= res.stage_ms["complete"] > 0
    assert res.counts["occluder_points"] > 0 and res.counts["occluder_refilled"] > 0
    # the boom is gone from the augmented view: it changed where the occluder is, and nowhere else
    changed = np.any(res.augmented != res_frame(drift), axis=2)
    assert changed[res.occluder_mask].mean() > 0.5
    assert changed[~_grown(res.occluder_mask)].mean() < 0.001
    # a frame without a new scan reuses the last one (latest data only)
    again = pipe.process(_frames(drift, 1), None)
    assert again.scan_seq == res.scan_seq and again.stage_ms["filter"] < 5 and again.flags == []


def res_frame(drift):
    return drift.camera_frame("cam_a", 0).image


def _grown(mask, px=12):
    import cv2

    return cv2.dilate(mask.astype(np.uint8), np.ones((2 * px + 1, 2 * px + 1), np.uint8)).astype(bool)


def test_toggles_and_novel_pose(drift, pipe):
    frames, scan = _frames(drift, 2), drift.lidar_scan(1)
    pipe.enabled["occluder"] = False
    try:
        res = pipe.process(frames, scan)
    finally:
        pipe.enabled["occluder"] = True
    np.testing.assert_array_equal(res.augmented, frames["cam_a"].image)
    assert res.occluder_mask is None
    pipe.enabled["novel"] = False
    try:
        assert pipe.process(frames, None).novel == {}
    finally:
        pipe.enabled["novel"] = True
    before = pipe.process(frames, None).novel["behind"]
    old = pipe.novel_cameras["behind"].world_from_camera.copy()
    pipe.set_novel_pose("behind", look_at([0.0, 1.0, 3.0], [12.0, 0.0, 1.0]))
    try:
        after = pipe.process(frames, None).novel["behind"]
    finally:
        pipe.set_novel_pose("behind", old)
    assert np.abs(after.astype(int) - before.astype(int)).mean() > 5
    with pytest.raises(KeyError, match="no novel view"):
        pipe.set_novel_pose("nowhere", np.eye(4))


def test_warm_up_compiles_every_kernel(pipe):
    # after construction each numba kernel of the stages has a compiled signature: no JIT inside the stream
    from teleview.depth import completion, ground, occluders, pierce, projection, temporal_filter
    from teleview.views import novel, occluder

    kernels = [
        completion._push_all,
        completion._pull_bilinear,
        completion._sanitise,
        completion._pull_colour,
        ground._seed_below,
        ground._fit_trimmed,
        pierce._far_where_empty,
        pierce._pierce_through,
        pierce._behind_boxes,
        projection._project_pinhole,
        occluders._rig_and_boxes,
        temporal_filter._filter_scan,
        occluder._pixels_of,
        occluder._refill_from_b,
        occluder._composite,
        novel._splat,
        novel._blend_map,
        novel._blend_gather,
        novel._merge,
        novel._push_colour,
        novel._pull_colour,
    ]
    assert all(k.signatures for k in kernels), [k.__name__ for k in kernels if not k.signatures]


# -- bad input: every case returns a valid result with a flag or a count ---------------------------------------
def test_empty_scan(drift, pipe):
    pipe.reset()
    res = pipe.process(_frames(drift, 0), Scan(np.zeros((0, 3), np.float32), "lidar", 0, 0))
    assert "empty_scan" in res.flags
    assert res.augmented.shape == (H, W, 3) and res.counts["scan_points"] == 0


def test_no_scan_yet(drift, pipe):
    pipe.reset()
    res = pipe.process(_frames(drift, 0), None)
    assert "no_scan" in res.flags and res.augmented is not None


def test_nan_and_inf_points(drift, pipe):
    pipe.reset()
    scan = drift.lidar_scan(0)
    pts = scan.points.copy()
    pts[::7] = np.nan
    pts[1::11, 0] = np.inf
    bad = Scan(
        pts, scan.lidar, scan.capture_ns, scan.seq, time_ns=scan.time_ns, beam=scan.beam, column=scan.column
    )
    res = pipe.process(_frames(drift, 0), bad)
    assert res.counts["scan_invalid"] >= len(pts) // 7
    assert not any(f.endswith("_failed") or "_failed:" in f for f in res.flags), res.flags
    assert all(np.isfinite(d).all() for d in res.depths.values())


def test_points_behind_the_cameras_and_no_overlap(drift, pipe):
    pipe.reset()
    scan = drift.lidar_scan(0)
    back = scan.points[:, 0] < -0.5  # only the points behind the machine (lidar x backwards)
    rear = Scan(
        scan.points[back],
        scan.lidar,
        scan.capture_ns,
        scan.seq,
        time_ns=scan.time_ns[back],
        beam=scan.beam[back],
        column=scan.column[back],
    )
    res = pipe.process(_frames(drift, 0), rear)
    assert "no_lidar_overlap: cam_a" in res.flags and "no_lidar_overlap: cam_b" in res.flags
    assert res.counts["cam_a_behind"] > 0.8 * len(rear)
    assert res.augmented.shape == (H, W, 3)


def test_missing_and_malformed_frames(drift, pipe):
    pipe.reset()
    frames = _frames(drift, 0)
    res = pipe.process({"cam_a": frames["cam_a"], "cam_b": None}, drift.lidar_scan(0))
    assert "missing_frame: cam_b" in res.flags and "occluder_no_helper_camera" in res.flags
    assert res.augmented.shape == (H, W, 3) and set(res.depths) == {"cam_a"} and res.novel
    small = Frame(np.zeros((10, 10, 3), np.uint8), "cam_b", 0, 0)
    res = pipe.process({"cam_a": frames["cam_a"], "cam_b": small}, None)
    assert any(f.startswith("bad_frame: cam_b") for f in res.flags)
    res = pipe.process({}, None)
    assert res.augmented is None and res.novel == {} and "missing_frame: cam_a" in res.flags


def test_stale_scan_is_flagged(drift, pipe):
    pipe.reset()
    pipe.process(_frames(drift, 0), drift.lidar_scan(0))
    res = pipe.process(_frames(drift, 20), None)  # 0.8 s later, still the first scan
    assert any(f.startswith("stale_scan") for f in res.flags)


def test_rig_without_lidar_is_refused_at_construction(drift):
    from teleview.rig import Rig

    with pytest.raises(ValueError, match="has no lidar"):
        ViewPipeline(Rig("r", dict(drift.rig.cameras)), warm_up=False)


def test_two_threads_give_the_serial_result(drift):
    """Threads (the cameras' completions, then the novel views, in parallel) must change the timing only: the
    serial pipeline, its completions in one thread too, is the oracle, compared pixel for pixel."""
    from teleview.depth import CompletionConfig

    serial = ViewPipeline(drift.rig, PipelineConfig(threads=1, completion_config=CompletionConfig(threads=1)))
    threaded = ViewPipeline(drift.rig, PipelineConfig(threads=2))
    for seq, scan in ((0, drift.lidar_scan(0)), (1, None), (3, drift.lidar_scan(1))):
        a = serial.process(_frames(drift, seq), scan)
        b = threaded.process(_frames(drift, seq), scan)
        assert a.flags == b.flags == []
        np.testing.assert_array_equal(a.augmented, b.augmented)
        assert set(a.novel) == set(b.novel) == {"behind", "between"}
        for name in a.novel:
            np.testing.assert_array_equal(a.novel[name], b.novel[name])
        for name in a.depths:
            np.testing.assert_array_equal(a.depths[name], b.depths[name])
        assert a.counts == b.counts
        assert b.stage_ms["novel"] > 0 and b.stage_ms["occluder"] > 0


def test_backend_choice_is_checked_and_auto_falls_back_to_the_cpu(drift):
    from teleview.depth import gpu

    assert not gpu.available()  # no CUDA on the test machine
    assert ViewPipeline(drift.rig, PipelineConfig(backend="auto"), warm_up=False).backend == "cpu"
    with pytest.raises(ValueError, match="CuPy and a CUDA device"):
        ViewPipeline(drift.rig, PipelineConfig(backend="gpu"), warm_up=False)
    with pytest.raises(ValueError, match="'auto', 'cpu' or 'gpu'"):
        ViewPipeline(drift.rig, PipelineConfig(backend="tpu"), warm_up=False)


def test_gpu_backend_routes_completion_and_views_through_the_gpu_path(drift, pipe, monkeypatch):
    """With the device check forced true, the pipeline calls depth.gpu.complete and views.gpu.render; those run
    with NumPy here (their own module finds no CUDA), so the serial CPU pipeline is the oracle: depths to float32
    rounding (numba's fastmath reorders a few float32 operations), views within 2 grey levels nearly everywhere."""
    import teleview.depth.gpu as dgpu
    import teleview.views.frame_stages as fs
    import teleview.views.pipeline as vp

    calls = {"complete": 0, "render": 0}
    real_complete, real_render = dgpu.complete, fs.gpu_render

    def counted(name, fn):
        def wrapper(*args, **kwargs):
            calls[name] += 1
            return fn(*args, **kwargs)

        return wrapper

    monkeypatch.setattr(vp, "resolve_backend", lambda backend: "gpu")  # the device check, forced
    monkeypatch.setattr(dgpu, "complete", counted("complete", real_complete))
    monkeypatch.setattr(fs, "gpu_render", counted("render", real_render))
    on_gpu = ViewPipeline(drift.rig, PipelineConfig(backend="gpu", threads=2), warm_up=False)
    assert on_gpu.backend == "gpu"
    pipe.reset()
    a = pipe.process(_frames(drift, 0), drift.lidar_scan(0))
    b = on_gpu.process(_frames(drift, 0), drift.lidar_scan(0))
    assert b.flags == [] and calls == {"complete": 2, "render": 2}
    for name in a.depths:
        np.testing.assert_allclose(b.depths[name], a.depths[name], rtol=1e-3)
    for name in a.novel:
        diff = np.abs(a.novel[name].astype(int) - b.novel[name].astype(int))
        # measured: 'between' identical; 'behind' (76 % holes, filled at half resolution) 8 % of pixels off by
        # 1-2 levels, 0.007 % by more: OpenCV's fixed-point INTER_LINEAR upsampling against the array code's
        assert np.mean(diff > 2) < 0.001
    np.testing.assert_array_equal(a.augmented, b.augmented)


def test_depth_is_completed_once_per_scan_unless_asked_per_frame(drift):
    """Default: the dense depth is completed when a scan arrives, guided by that frame, and kept until the next
    scan; with depth_per_frame it is completed again, guided by each frame. Oracle: depth.complete called on the
    same sparse depth with the frame the scan arrived with (the guide), at the depth resolution."""
    from teleview.depth import complete
    from teleview.geometry import resize_to

    per_scan = ViewPipeline(drift.rig, PipelineConfig(threads=1))
    per_frame = ViewPipeline(drift.rig, PipelineConfig(threads=1, depth_per_frame=True))
    f0, f5 = _frames(drift, 0), _frames(drift, 5)  # 0.2 s apart: the person has moved
    scan = drift.lidar_scan(0)
    first = per_scan.process(f0, scan)
    later = per_scan.process(f5, None)
    assert later.depths["cam_b"] is first.depths["cam_b"]  # kept, not recomputed
    assert later.stage_ms["complete"] < first.stage_ms["complete"]
    # ... but the novel views use the new frame's colours
    assert not np.array_equal(later.novel["between"], first.novel["between"])
    sparse = per_scan.products.sparse["cam_b"]
    dcam = per_scan.depth_camera("cam_b")
    guide0 = resize_to(f0["cam_b"].image, dcam.height, dcam.width)
    np.testing.assert_array_equal(later.depths["cam_b"], complete(sparse, guide0, method="guided"))
    # per frame: guided by frame 5, which differs from frame 0 where the person moved
    per_frame.process(f0, scan)
    pf = per_frame.process(f5, None)
    guide5 = resize_to(f5["cam_b"].image, dcam.height, dcam.width)
    np.testing.assert_array_equal(pf.depths["cam_b"], complete(sparse, guide5, method="guided"))
    assert not np.array_equal(pf.depths["cam_b"], later.depths["cam_b"])
    # a new scan is completed again
    nxt = per_scan.process(f5, drift.lidar_scan(1))
    assert nxt.depths["cam_b"] is not first.depths["cam_b"]


def _with_rig(frames: dict, rig) -> dict:
    return {n: Frame(f.image, f.camera, f.capture_ns, f.seq, rig=rig) for n, f in frames.items()}


def test_a_frame_with_its_own_rig_retargets_the_pipeline(drift):
    """Frames that carry another rig (Frame.rig: per-frame calibration and size, as KITTI object frames) re-target
    the pipeline. Oracle: a pipeline made for that rig from the start, on the same frames and scan."""
    sim = pytest.importorskip("teleview.sim")
    other = sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(240, 136).with_lidar(columns=512))
    pipe = ViewPipeline(drift.rig, PipelineConfig(threads=1), warm_up=False)
    assert pipe.process(_frames(drift, 0), drift.lidar_scan(0)).augmented.shape == (H, W, 3)
    frames, scan = _with_rig(_frames(other, 0), other.rig), other.lidar_scan(0)
    res = pipe.process(frames, scan)
    assert pipe.rig is other.rig and pipe.rig_changes == 1 and res.counts["rig_changed"] == 1
    assert res.flags == [] and res.augmented.shape == (136, 240, 3)
    assert pipe.novel_cameras["behind"].size == (120, 68)
    fresh = ViewPipeline(other.rig, PipelineConfig(threads=1), warm_up=False).process(frames, scan)
    np.testing.assert_array_equal(res.augmented, fresh.augmented)
    for name in ("cam_a", "cam_b"):
        np.testing.assert_array_equal(res.depths[name], fresh.depths[name])
    for name in ("behind", "between"):
        np.testing.assert_array_equal(res.novel[name], fresh.novel[name])
    # the same rig again: no change; a camera's frame still carrying the old rig is left out, and said so
    again = pipe.process(frames, None)
    assert "rig_changed" not in again.counts and pipe.rig_changes == 1
    mixed = dict(frames, cam_b=drift.camera_frame("cam_b", 1))
    mixed["cam_b"] = Frame(mixed["cam_b"].image, "cam_b", 0, 1, rig=drift.rig)
    out = pipe.process(mixed, None)
    assert pipe.rig is other.rig
    assert any(f.startswith("other_rig_frame: cam_b") for f in out.flags), out.flags


def test_a_frame_rig_the_pipeline_cannot_use_is_flagged_and_the_old_rig_kept(drift):
    from teleview.rig import Rig

    pipe = ViewPipeline(drift.rig, PipelineConfig(threads=1), warm_up=False)
    no_lidar = Rig("no-lidar", dict(drift.rig.cameras))
    res = pipe.process(_with_rig(_frames(drift, 0), no_lidar), drift.lidar_scan(0))
    assert pipe.rig is drift.rig and pipe.errors == {"rig": 1}
    assert any(
        f.startswith("rig_failed: ValueError: ViewPipeline: rig 'no-lidar' has no lidar") for f in res.flags
    )
    # its frames do not belong to the pipeline's rig: left out, not drawn with the wrong calibration
    assert res.augmented is None and res.depths == {}
    assert any(f.startswith("other_rig_frame: cam_a") for f in res.flags)
    named = ViewPipeline(drift.rig, PipelineConfig(augmented_camera="cam_a", threads=1), warm_up=False)
    with pytest.raises(KeyError, match="no camera 'cam_a'"):
        named.set_rig(Rig("other", {"cam_b": drift.rig.cameras["cam_b"]}, dict(drift.rig.lidars)))
    assert named.rig is drift.rig and named.camera_a == "cam_a" and named.rig_changes == 0


def test_one_camera_without_an_occluder_gives_every_view(drift):
    """A rig of one camera and a lidar, no occluder: the augmented view is the camera's frame as it is, the depth
    is completed and both novel views are splatted from that one camera."""
    from teleview.rig import Rig

    rig = Rig("one", {"cam_a": drift.rig.cameras["cam_a"]}, dict(drift.rig.lidars))
    pipe = ViewPipeline(rig, PipelineConfig(threads=1), warm_up=False)
    frames = {"cam_a": drift.camera_frame("cam_a", 0)}
    res = pipe.process(frames, drift.lidar_scan(0))
    assert res.flags == []
    np.testing.assert_array_equal(res.augmented, frames["cam_a"].image)
    assert set(res.depths) == {"cam_a"} and (res.depths["cam_a"] > 0).mean() > 0.99
    assert set(res.novel) == {"behind", "between"}
    # 'between' stands where camera A stands: it sees (nearly) all of A's picture
    assert res.counts["novel_between_holes"] < 0.05 * (W // 2) * (H // 2)
    assert res.counts["novel_behind_holes"] < (W // 2) * (H // 2)


def test_reset_forgets_the_scan_and_its_counts(drift):
    """After reset (a seek, a gap) nothing of the last scan is reported: no points, no filter counts."""
    p = ViewPipeline(drift.rig, PipelineConfig(), warm_up=False)
    res = p.process(_frames(drift, 0), drift.lidar_scan(0))
    assert res.counts["scan_points"] > 0 and "filter_filled" in res.counts
    p.reset()
    res = p.process(_frames(drift, 1), None)
    assert "no_scan" in res.flags and "filter_filled" not in res.counts and res.counts["scan_points"] == 0


def test_depth_camera_is_the_size_of_the_depth_images(drift, pipe):
    res = pipe.process(_frames(drift, 0), drift.lidar_scan(0))
    for name, depth in res.depths.items():
        cam = pipe.depth_camera(name)
        assert depth.shape == (cam.height, cam.width)
        assert cam.width == round(drift.rig.camera(name).width * PipelineConfig().depth_scale)


def test_flags_carry_their_kind(drift, pipe):
    res = pipe.process({"cam_a": drift.camera_frame("cam_a", 0)}, drift.lidar_scan(0))
    missing = [f for f in res.flags if f.kind == "missing_frame"]
    assert missing == ["missing_frame: cam_b"] and isinstance(missing[0], str)
