"""Novel views and occluder removal, on real stereo ground truth and on the simulator's exact renders.

Oracles: the Middlebury motorcycle's right image and ground-truth disparity (scikit-image), the sim's ground-truth
renders (``MineDrift.render`` / ``ground_truth``) and, for "where camera B sees", visibility decided from the sim's
exact depth of both cameras.
"""

from __future__ import annotations

import numpy as np
import pytest

from teleview.depth import complete
from teleview.geometry import CameraModel, as_transform
from teleview.rig import CameraSpec, Rig
from teleview.views import (
    PipelineConfig,
    RenderConfig,
    ViewPipeline,
    box_silhouette,
    fill_holes,
    remove_occluder,
    render,
)

MB_F_PX, MB_BASELINE_M, MB_DOFFS_PX, MB_CX, MB_CY = 994.978, 0.193001, 31.086, 311.193, 254.877


def psnr(a, b, mask):
    err = (a.astype(np.float64) - b.astype(np.float64))[mask]
    return 10 * np.log10(255.0**2 / max(np.mean(err**2), 1e-12))


def ssim_over(a, b, mask):
    from skimage.metrics import structural_similarity

    _, smap = structural_similarity(a, b, channel_axis=2, full=True, data_range=255)
    return float(smap.mean(axis=2)[mask].mean())


@pytest.fixture(scope="module")
def motorcycle_rig():
    skd = pytest.importorskip("skimage.data")
    left, right, disp = skd.stereo_motorcycle()
    h, w = disp.shape
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.zeros((h, w), np.float32)
    depth[valid] = MB_F_PX * MB_BASELINE_M / (disp[valid] + MB_DOFFS_PX)
    cam_l = CameraModel("left", w, h, [[MB_F_PX, 0, MB_CX], [0, MB_F_PX, MB_CY], [0, 0, 1]])
    # the right camera: baseline along camera x, principal point shifted by doffs (Middlebury calib)
    cam_r = CameraModel(
        "right",
        w,
        h,
        [[MB_F_PX, 0, MB_CX + MB_DOFFS_PX], [0, MB_F_PX, MB_CY], [0, 0, 1]],
        world_from_camera=as_transform(None, [MB_BASELINE_M, 0, 0]),
    )
    rig = Rig("middlebury", {"left": CameraSpec(cam_l)})
    return rig, cam_l, cam_r, left, right, complete(depth, left)


def test_motorcycle_left_warped_to_the_right_camera(motorcycle_rig):
    rig, _, cam_r, left, right, dense = motorcycle_rig
    res = render(rig, {"left": left}, {"left": dense}, cam_r)
    everything = np.ones(right.shape[:2], bool)
    covered, total, unwarped = (
        psnr(res.image, right, res.covered),
        psnr(res.image, right, everything),
        psnr(left, right, everything),
    )
    # measured: 27.0 dB over covered pixels (87 %), 23.4 dB over all pixels; the unwarped left image: 12.6 dB
    assert covered > 25.0 and total > 21.0
    assert total > unwarped + 8
    assert 0.8 < res.covered.mean() < 0.95
    assert res.n_holes == (~res.covered).sum() and res.n_cameras == 1


def test_rendering_the_source_camera_gives_its_image_back(motorcycle_rig):
    rig, cam_l, _, left, _, dense = motorcycle_rig
    res = render(rig, {"left": left}, {"left": dense}, cam_l)
    assert res.covered.mean() > 0.999
    assert psnr(res.image, left, res.covered) > 45
    np.testing.assert_allclose(res.depth[res.covered], dense[res.covered], rtol=1e-4)


def two_camera_scene():
    """Two cameras looking at a red near square (2 m, x and y in [-0.3, 0.3]) in front of a blue far wall (10 m),
    and a virtual camera between them: (rig, images, depths, virtual)."""
    h, w, f = 60, 80, 60.0
    k = [[f, 0, 39.5], [0, f, 29.5], [0, 0, 1]]
    cams = {
        n: CameraModel(n, w, h, k, world_from_camera=as_transform(None, [x, 0, 0]))
        for n, x in (("a", -0.1), ("b", 0.1))
    }
    rig = Rig("two", {n: CameraSpec(c) for n, c in cams.items()})
    images, depths = {}, {}
    for n, c in cams.items():
        img = np.zeros((h, w, 3), np.uint8)
        img[...] = (0, 0, 200)
        d = np.full((h, w), 10.0, np.float32)
        # the near square as this camera sees it, from the pinhole projection of its corners
        u0, u1 = (f * (-0.3 - c.centre_in_world[0]) / 2 + 39.5), (f * (0.3 - c.centre_in_world[0]) / 2 + 39.5)
        cols = (np.arange(w) >= np.ceil(u0)) & (np.arange(w) <= np.floor(u1))
        rows = np.abs(np.arange(h) - 29.5) <= f * 0.3 / 2
        img[np.ix_(rows, cols)] = (200, 0, 0)
        d[np.ix_(rows, cols)] = 2.0
        images[n], depths[n] = img, d
    return rig, images, depths, CameraModel("v", w, h, k)


def test_the_nearer_surface_wins_and_cameras_blend():
    rig, images, depths, virtual = two_camera_scene()
    res = render(rig, images, depths, virtual, RenderConfig(fill_holes=False))
    centre = res.image[25:35, 35:45]
    assert (centre[..., 0] > 150).all() and (
        centre[..., 2] < 50
    ).all()  # the near square, not the wall behind it
    assert np.allclose(res.depth[25:35, 35:45], 2.0, rtol=1e-3)
    assert (res.image[5, 5] == (0, 0, 200)).all() and res.depth[5, 5] == pytest.approx(10.0, rel=1e-3)


def test_render_without_inputs_is_black_and_uncovered():
    cam = CameraModel("v", 40, 30, [[30.0, 0, 19.5], [0, 30.0, 14.5], [0, 0, 1]])
    rig = Rig("r", {"a": CameraSpec(cam.with_pose(np.eye(4)).__class__("a", 40, 30, cam.K))})
    res = render(rig, {}, {}, cam)
    assert not res.covered.any() and not res.image.any() and res.n_cameras == 0
    # a frame without a depth (and a depth without a frame) is left out, not an error
    res = render(rig, {"a": np.zeros((30, 40, 3), np.uint8)}, {}, cam)
    assert res.n_cameras == 0


def test_fill_holes_takes_the_far_side():
    img = np.zeros((20, 40, 3), np.uint8)
    img[:, :20] = 50  # near object on the left
    img[:, 22:] = 200  # far background on the right
    depth = np.zeros((20, 40), np.float32)
    depth[:, :20], depth[:, 22:] = 2.0, 20.0
    known = depth > 0
    out = fill_holes(img, known, depth)
    assert (out[known] == img[known]).all()
    assert out[:, 20:22].mean() > 125  # the hole between them looks like the background


# -- on the simulator ------------------------------------------------------------------------------------------
SIM_W, SIM_H = 640, 360


@pytest.fixture(scope="module")
def drift():
    sim = pytest.importorskip("teleview.sim")
    return sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(SIM_W, SIM_H))


@pytest.fixture(scope="module")
def sim_run(drift):
    """The pipeline over the first frames, with its default scales (depth and novel views at half resolution)."""
    pipe = ViewPipeline(drift.rig, PipelineConfig())
    res = frames = None
    for seq in range(0, 8, 2):
        frames = {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}
        res = pipe.process(frames, drift.lidar_scan(seq * 10 // 25))
    return pipe, frames, res


def _seen_by_b(drift, t_a, t_b):
    a, b = drift.rig.camera("cam_a"), drift.rig.camera("cam_b")
    ga, gb = drift.ground_truth("cam_a", t_a), drift.ground_truth("cam_b", t_b)
    rows, cols = np.nonzero(ga.occluder_mask)
    z = ga.depth_without_occluder[rows, cols].astype(float)
    ok = z > 0
    uv, zb = b.project(a.unproject(np.column_stack([cols, rows]).astype(float)[ok], z[ok]))
    inside = b.in_image(uv)
    ub = np.clip(np.rint(uv[:, 0]), 0, b.width - 1).astype(int)
    vb = np.clip(np.rint(uv[:, 1]), 0, b.height - 1).astype(int)
    vis = inside & (gb.depth[vb, ub] >= zb * 0.98) & ~gb.occluder_mask[vb, ub]
    seen = np.zeros(ga.occluder_mask.shape, bool)
    seen[rows[ok][vis], cols[ok][vis]] = True
    return ga, gb, seen


def test_box_silhouette_is_the_sim_occluder_mask(drift):
    gt = drift.ground_truth("cam_a", 0)
    sil = box_silhouette(drift.rig.occluders["boom"], drift.rig.camera("cam_a"))
    iou = (sil & gt.occluder_mask).sum() / (sil | gt.occluder_mask).sum()
    assert iou > 0.95


def test_occluder_refill_with_exact_depth(drift):
    """The refill itself, fed the sim's exact depths: the issue's 30 dB / 0.9 SSIM where B sees."""
    fa, fb = drift.camera_frame("cam_a", 0), drift.camera_frame("cam_b", 0)
    ga, gb, seen = _seen_by_b(drift, fa.capture_ns, fb.capture_ns)
    a, b = drift.rig.camera("cam_a"), drift.rig.camera("cam_b")
    res = remove_occluder(
        fa.image, a, ga.depth_without_occluder, ga.occluder_mask, fb.image, b, gb.depth, gb.occluder_mask
    )
    assert seen.sum() > 0.3 * ga.occluder_mask.sum()
    # measured: 35.3 dB, SSIM 0.93
    assert psnr(res.image, ga.image_without_occluder, seen) >= 30
    assert ssim_over(res.image, ga.image_without_occluder, seen) >= 0.9
    assert res.n_refilled + res.n_unseen == ga.occluder_mask.sum()


def test_pipeline_occluder_removal_on_the_sim(drift, sim_run):
    pipe, frames, res = sim_run
    ga, _, seen = _seen_by_b(drift, frames["cam_a"].capture_ns, frames["cam_b"].capture_ns)
    p = psnr(res.augmented, ga.image_without_occluder, seen)
    s = ssim_over(res.augmented, ga.image_without_occluder, seen)
    before = psnr(frames["cam_a"].image, ga.image_without_occluder, seen)
    # measured: 36.2 dB and SSIM 0.911 from the pipeline's own depth; with the boom left in: 9.6 dB
    print(f"occluder refill where B sees: {p:.1f} dB, SSIM {s:.3f}; unrefilled {before:.1f} dB")
    assert p >= 30 and before < 15
    assert s >= 0.9
    mask_iou = (res.occluder_mask & ga.occluder_mask).sum() / (res.occluder_mask | ga.occluder_mask).sum()
    assert mask_iou > 0.85


def seen_by_some_camera(drift, cam, depth, frames):
    """Pixels of the virtual ``cam`` (its true ``depth``) whose surface point cam_a or cam_b sees in ``frames``
    (the sim's exact depth without the occluder, 2 % tolerance)."""
    v, u = np.nonzero(depth > 0)
    pts = cam.unproject(np.column_stack([u, v]).astype(float), depth[v, u])
    seen = np.zeros(depth.shape, bool)
    for name in ("cam_a", "cam_b"):
        c = drift.rig.camera(name)
        gt = drift.ground_truth(name, frames[name].capture_ns)
        uv, z = c.project(pts)
        ok = c.in_image(uv) & (z > 0)
        uu = np.clip(np.rint(uv[:, 0]), 0, c.width - 1).astype(int)
        vv = np.clip(np.rint(uv[:, 1]), 0, c.height - 1).astype(int)
        ok &= gt.depth_without_occluder[vv, uu] >= z * 0.98
        seen[v[ok], u[ok]] = True
    return seen


def test_pipeline_novel_view_between_the_cameras(drift, sim_run):
    pipe, frames, res = sim_run
    cam = pipe.novel_cameras["between"]
    t = frames["cam_a"].capture_ns
    img, depth = drift.render(cam, t, with_occluder=False)
    assert img.shape[:2] == res.novel["between"].shape[:2]
    seen = seen_by_some_camera(drift, cam, depth, frames)
    assert seen.mean() > 0.5
    value = psnr(res.novel["between"], img, seen)
    print(f"novel view 'between': {value:.1f} dB over {seen.mean():.0%} of its pixels")
    assert value >= 28


def test_occluder_refill_in_bands_of_pixels_is_the_serial_refill(drift):
    """The refill from B split over threads must equal the one-thread refill pixel for pixel (the oracle)."""
    from teleview.views import OccluderConfig

    fa, fb = drift.camera_frame("cam_a", 0), drift.camera_frame("cam_b", 0)
    ga, gb = drift.ground_truth("cam_a", fa.capture_ns), drift.ground_truth("cam_b", fb.capture_ns)
    a, b = drift.rig.camera("cam_a"), drift.rig.camera("cam_b")
    args = (fa.image, a, ga.depth_without_occluder, ga.occluder_mask, fb.image, b, gb.depth, gb.occluder_mask)
    one = remove_occluder(*args, OccluderConfig(threads=1))
    assert ga.occluder_mask.sum() > 20_000  # enough pixels that the refill is split
    for threads in (2, 3):
        split = remove_occluder(*args, OccluderConfig(threads=threads))
        np.testing.assert_array_equal(split.image, one.image)
        assert (split.n_refilled, split.n_unseen) == (one.n_refilled, one.n_unseen)


@pytest.mark.parametrize("fp", [0, 6])
def test_occluder_mask_geometry_is_the_whole_image_computation(fp):
    """The refill's pixels (mask plus seam ring) are found inside the mask's grown bounding box; oracle: the same
    dilation and np.nonzero over the whole image, for a mask with parts touching three image borders."""
    import cv2

    from teleview.views.occluder import _GEOMETRY, _mask_geometry

    rng = np.random.default_rng(3)
    h, w = 240, 320
    mask = np.zeros((h, w), bool)
    mask[60:200, 90:250] = rng.random((140, 160)) > 0.4
    mask[0:20, w - 30 : w] = True
    mask[h - 2 : h, 0:4] = True
    _GEOMETRY.clear()
    g = _mask_geometry(mask, h, w, fp)
    work = mask
    if fp:
        ker = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * fp + 1,) * 2)
        work = cv2.dilate(mask.view(np.uint8), ker).view(bool)
    rows, cols = np.nonzero(work)
    np.testing.assert_array_equal(g["rows"], rows)
    np.testing.assert_array_equal(g["cols"], cols)
    np.testing.assert_array_equal(g["in_mask"], mask[rows, cols])
    r0, r1, c0, c1 = g["bbox"]
    assert (r0, r1, c0, c1) == (
        max(0, rows.min() - 2),
        min(h, rows.max() + 3),
        max(0, cols.min() - 2),
        min(w, cols.max() + 3),
    )
    np.testing.assert_array_equal(g["rr"], rows - r0)
    assert g["n_mask"] == mask.sum()


def test_splat_cache_gives_the_full_splat_of_each_new_frame(drift):
    """Between scans the pipeline keeps each view's splat geometry and looks up only the new frame's colours.
    Oracle: render() without a cache on the same inputs. The cache is used only while the depth object, the skip
    mask object and the view's pose and intrinsics are the same; otherwise it splats again."""
    from teleview.views import render

    pipe = ViewPipeline(drift.rig, PipelineConfig(threads=1))
    f0 = {n: drift.camera_frame(n, 0) for n in drift.rig.cameras}
    res = pipe.process(f0, drift.lidar_scan(0))
    depths = res.depths
    skip = {n: m for n, m in pipe.products.masks_small.items() if n != pipe.camera_a}
    view = pipe.novel_cameras["between"]
    cache: dict = {}
    maps = []
    for seq in (0, 3, 6):  # frames move (the person walks) while depth and view stay
        frames = {n: drift.camera_frame(n, seq).image for n in drift.rig.cameras}
        got = render(drift.rig, frames, depths, view, skip=skip, cache=cache)
        want = render(drift.rig, frames, depths, view, skip=skip)
        np.testing.assert_array_equal(got.image, want.image)
        np.testing.assert_array_equal(got.depth, want.depth)
        assert got.n_holes == want.n_holes
        maps.append(cache["_map"])
    # frames 3 and 6 came from the blend map kept at frame 0 (a weighted gather, no splat and no merge)
    assert maps[0] is maps[1] is maps[2] and got.depth is maps[0]["depth"]
    assert set(cache) - {"_map"} == set(drift.rig.cameras)
    kept = {n: e["winner"] for n, e in cache.items() if n != "_map"}
    # a moved view splats again (and gives the full splat)
    moved = view.with_pose(view.world_from_camera @ as_transform(None, [0.3, 0.0, 0.0]))
    got = render(drift.rig, frames, depths, moved, skip=skip, cache=cache)
    np.testing.assert_array_equal(got.image, render(drift.rig, frames, depths, moved, skip=skip).image)
    assert all(cache[n]["winner"] is not kept[n] for n in kept)
    assert cache["_map"] is not maps[0]
    # a new depth object (a new scan) splats again
    new_depths = {n: d.copy() * 1.01 for n, d in depths.items()}
    got = render(drift.rig, frames, new_depths, moved, skip=skip, cache=cache)
    np.testing.assert_array_equal(got.image, render(drift.rig, frames, new_depths, moved, skip=skip).image)


def test_kept_refill_and_blend_geometry_give_the_full_pipeline_output(drift):
    """Between scans the occluder refill keeps where in B each masked pixel of A looks, and each novel view which
    source pixels it blends; only colours are sampled again. Oracle: the same pipeline with both caches emptied
    before every frame (a full refill and splat each time), byte for byte, over frames with and without a scan."""
    kept = ViewPipeline(drift.rig, PipelineConfig(threads=1))
    full = ViewPipeline(drift.rig, PipelineConfig(threads=1))
    for seq in range(6):
        frames = {n: drift.camera_frame(n, seq) for n in drift.rig.cameras}
        scan = drift.lidar_scan(seq // 3) if seq % 3 == 0 else None
        a = kept.process(frames, scan)
        full._splats.clear()
        full._refill.clear()
        b = full.process(frames, scan)
        np.testing.assert_array_equal(a.augmented, b.augmented)
        assert a.novel.keys() == b.novel.keys()
        for k in a.novel:
            np.testing.assert_array_equal(a.novel[k], b.novel[k])
    assert kept._refill and all("_map" in c for c in kept._splats.values())  # the kept paths ran
