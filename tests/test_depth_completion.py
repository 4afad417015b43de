"""Depth completion: the guided default against the IP-Basic baseline on real ground truth, and bad input.

Oracles: the Middlebury 2014 motorcycle's dense ground-truth disparity (shipped in scikit-image, calibration from
its docstring) and the KITTI lidar points themselves (10 % held out with a fixed seed).
"""

from __future__ import annotations

import numpy as np
import pytest

from teleview.depth import complete

# Middlebury motorcycle at a quarter of full size (skimage.data.stereo_motorcycle docstring)
MB_F_PX, MB_BASELINE_M, MB_DOFFS_PX = 994.978, 0.193001, 31.086


@pytest.fixture(scope="module")
def motorcycle():
    skd = pytest.importorskip("skimage.data")
    left, right, disp = skd.stereo_motorcycle()
    valid = np.isfinite(disp) & (disp > 0)
    depth = np.zeros(disp.shape, np.float32)
    depth[valid] = MB_F_PX * MB_BASELINE_M / (disp[valid] + MB_DOFFS_PX)
    return left, right, disp, valid, depth


def _disparity(depth_m):
    return np.where(depth_m > 0, MB_F_PX * MB_BASELINE_M / np.maximum(depth_m, 1e-6) - MB_DOFFS_PX, 0)


def test_guided_beats_ipbasic_on_middlebury(motorcycle):
    left, _, disp, valid, depth = motorcycle
    sampled = np.zeros_like(valid)
    sampled[::6, ::2] = True  # the lidar-like pattern: every 6th row, every 2nd column
    sparse = np.where(sampled & valid, depth, 0).astype(np.float32)
    ev = valid & ~sampled
    out = {}
    for method in ("ipbasic", "guided"):
        err = _disparity(complete(sparse, left, method=method))[ev] - disp[ev]
        out[method] = (float(np.sqrt(np.mean(err**2))), float(np.mean(np.abs(err) > 1)))
    # measured: ipbasic 2.30 px / 6.4 %, guided 2.00 px / 6.2 %
    assert out["guided"][0] < out["ipbasic"][0]
    assert out["guided"][0] < 2.2 and out["guided"][1] < 0.07
    assert out["ipbasic"][0] < 3.0  # the baseline is a fair one, not a strawman


def _kitti_frame(root, fid):
    cv2 = pytest.importorskip("cv2")
    cal = {}
    for line in (root / "calib" / f"{fid}.txt").read_text().splitlines():
        if ":" in line:
            k, v = line.split(":", 1)
            cal[k] = np.array(v.split(), float)
    p2 = cal["P2"].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = cal["R0_rect"].reshape(3, 3)
    tr = np.eye(4)
    tr[:3] = cal["Tr_velo_to_cam"].reshape(3, 4)
    img = cv2.cvtColor(cv2.imread(str(root / "image_2" / f"{fid}.png")), cv2.COLOR_BGR2RGB)
    pts = np.fromfile(root / "velodyne" / f"{fid}.bin", np.float32).reshape(-1, 4)[:, :3]
    x = np.c_[pts, np.ones(len(pts))] @ (p2 @ r0 @ tr).T
    z = x[:, 2]
    ok = z > 0.5
    u = np.rint(x[ok, 0] / z[ok]).astype(int)
    v = np.rint(x[ok, 1] / z[ok]).astype(int)
    z = z[ok]
    h, w = img.shape[:2]
    inb = (u >= 0) & (u < w) & (v >= 0) & (v < h)
    order = np.argsort(-z[inb])
    depth = np.zeros((h, w), np.float32)
    depth[v[inb][order], u[inb][order]] = z[inb][order]  # nearest point wins (written last)
    return img, depth


@pytest.mark.data
@pytest.mark.parametrize("fid", ["000000", "000001"])
def test_guided_beats_ipbasic_on_kitti_held_out_points(data_dir, fid):
    img, depth = _kitti_frame(data_dir / "kitti" / "object", fid)
    vv, uu = np.nonzero(depth)
    hold = np.random.default_rng(0).random(vv.size) < 0.10
    sparse = depth.copy()
    sparse[vv[hold], uu[hold]] = 0
    truth = depth[vv[hold], uu[hold]]
    rmse = {}
    for method in ("ipbasic", "guided"):
        err = complete(sparse, img, method=method)[vv[hold], uu[hold]] - truth
        rmse[method] = float(np.sqrt(np.mean(err**2)))
    # measured: 000000 ipbasic 3.35 m, guided 2.99 m; 000001 ipbasic 1.15 m, guided 1.08 m
    assert rmse["guided"] < rmse["ipbasic"]


@pytest.mark.data
@pytest.mark.parametrize("fid", ["000000", "000001"])
def test_rings_beats_guided_and_ipbasic_on_kitti_held_out_points(data_dir, fid):
    """The same held-out points as above; 'rings' needs no image (given here, it picks sides across rings)."""
    img, depth = _kitti_frame(data_dir / "kitti" / "object", fid)
    vv, uu = np.nonzero(depth)
    hold = np.random.default_rng(0).random(vv.size) < 0.10
    sparse = depth.copy()
    sparse[vv[hold], uu[hold]] = 0
    truth = depth[vv[hold], uu[hold]]
    err = {
        m: complete(sparse, img, method=m)[vv[hold], uu[hold]] - truth for m in ("rings", "guided", "ipbasic")
    }
    rmse = {m: float(np.sqrt(np.mean(e**2))) for m, e in err.items()}
    mae = {m: float(np.mean(np.abs(e))) for m, e in err.items()}
    # measured: 000000 rings 2.96 / 0.45 m; 000001 rings 0.90 / 0.22 m
    assert rmse["rings"] < min(rmse["guided"], rmse["ipbasic"])
    assert mae["rings"] < min(mae["guided"], mae["ipbasic"])


def _two_regions():
    h, w = 120, 160
    img = np.zeros((h, w, 3), np.uint8)
    img[:, : w // 2] = (200, 40, 40)
    img[:, w // 2 :] = (40, 40, 200)
    truth = np.where(np.arange(w)[None, :] < w // 2, 2.0, 10.0).astype(np.float32) * np.ones(
        (h, 1), np.float32
    )
    sparse = np.zeros_like(truth)
    sparse[3::8, 1::6] = truth[3::8, 1::6]  # columns 79 and 85 straddle the edge at 80
    return img, truth, sparse


def test_guided_keeps_depth_edges_at_colour_edges():
    img, truth, sparse = _two_regions()
    bad = {
        m: int((np.abs(complete(sparse, img, method=m) - truth) > 0.5).sum()) for m in ("guided", "ipbasic")
    }
    # a colour-blind fill smears across the edge; the guided fill follows the colour edge
    assert bad["guided"] < 0.2 * bad["ipbasic"]
    assert bad["guided"] < 0.01 * truth.size


def test_guided_keeps_samples_and_fills_everything():
    img, truth, sparse = _two_regions()
    out = complete(sparse, img)
    s = sparse > 0
    np.testing.assert_array_equal(out[s], sparse[s])
    assert np.all(out > 0) and np.all(np.isfinite(out)) and out.dtype == np.float32


def test_slanted_plane_is_interpolated():
    # depth of a floor seen by a pinhole camera 2 m above it: z = f h / (v - cy) below the horizon
    h, w, f, cy = 90, 120, 100.0, 10.0
    v = np.arange(h, dtype=np.float32)[:, None] * np.ones((1, w), np.float32)
    truth = (f * 2.0 / (v - cy + 20)).astype(np.float32)
    sparse = np.zeros_like(truth)
    sparse[::6, ::2] = truth[::6, ::2]
    img = np.full((h, w, 3), 128, np.uint8)
    for method in ("guided", "ipbasic", "rings"):
        out = complete(sparse, img, method=method)
        rel = np.abs(out - truth) / truth
        assert np.median(rel[6:-6]) < 0.03, method


def test_no_samples_gives_unknown_not_an_error():
    img = np.zeros((20, 30, 3), np.uint8)
    for method in ("guided", "ipbasic", "rings"):
        out = complete(np.zeros((20, 30), np.float32), img, method=method)
        assert out.shape == (20, 30) and not out.any()


def test_non_finite_and_negative_samples_count_as_unknown():
    img, truth, sparse = _two_regions()
    bad = sparse.copy()
    bad[0, :10] = np.nan
    bad[1, :10] = np.inf
    bad[2, :10] = -3.0
    for method in ("guided", "ipbasic", "rings"):
        np.testing.assert_allclose(complete(bad, img, method=method), complete(sparse, img, method=method))


def test_bad_arguments_name_what_was_expected():
    img = np.zeros((20, 30, 3), np.uint8)
    with pytest.raises(ValueError, match="method must be one of"):
        complete(np.zeros((20, 30), np.float32), img, method="nearest")
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        complete(np.zeros((20, 30), np.float32), np.zeros((20, 31, 3), np.uint8))
    with pytest.raises(ValueError, match="needs the RGB image"):
        complete(np.zeros((20, 30), np.float32), None)
    with pytest.raises(ValueError, match=r"must be \(H, W\)"):
        complete(np.zeros((20, 30, 1), np.float32), img)


@pytest.mark.parametrize("threads,radius", [(2, 0), (3, 0), (2, 1)])
def test_threads_split_rows_without_changing_the_result(motorcycle, threads, radius):
    """Guided completion over bands of rows in threads must equal the one-thread result bit for bit (the serial
    kernel is the oracle); the ignore mask is set on part of the image so that path is split too."""
    from teleview.depth import CompletionConfig

    left, _, _, valid, depth = motorcycle
    sampled = np.zeros_like(valid)
    sampled[::6, ::2] = True
    sparse = np.where(sampled & valid, depth, 0).astype(np.float32)
    ignore = np.zeros(valid.shape, bool)
    ignore[100:220, 300:500] = True
    serial = complete(sparse, left, config=CompletionConfig(threads=1, radius=radius), ignore_colour=ignore)
    split = complete(
        sparse, left, config=CompletionConfig(threads=threads, radius=radius), ignore_colour=ignore
    )
    assert sparse.size >= 60_000  # large enough that level 0 is split
    np.testing.assert_array_equal(serial, split)
