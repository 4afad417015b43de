"""Depth completion on real lidar: the ``rings`` method against its baselines, and the evaluation behind
``teleview eval depth``.

Oracles: the KITTI lidar points themselves (10 % held out with a fixed seed), scipy's ``griddata`` (the linear
interpolation baseline, computed here independently at the held-out pixels), IP-Basic as teleview implements it
(pinned to the reference code elsewhere), analytic planes (a plane's inverse depth is linear in the pixel
coordinates), and the Velodyne HDL-64E's layout (64 lasers, elevations top to bottom).
"""

from __future__ import annotations

import json

import numpy as np
import pytest
from scipy.interpolate import griddata

from teleview.depth import ALONG_RING, EXTENDED, MEASURED, complete, complete_rings
from teleview.evaluation import depth as ev


def _plane_depth(h, w, f=300.0, cx=None, cy=None, normal=(0.0, -1.0, 0.2), offset=2.0):
    """Depth along z of the plane n . X = offset seen by a pinhole camera: 1/z = (n . ray) / offset."""
    cx = w / 2 if cx is None else cx
    cy = 0.0 if cy is None else cy
    v, u = np.mgrid[0:h, 0:w].astype(np.float64)
    ray_dot_n = normal[0] * (u - cx) / f + normal[1] * (v - cy) / f * -1 + normal[2]
    return (offset / ray_dot_n).astype(np.float32)


def _ring_samples(depth, ring_step=6, col_step=2, slope=0.05):
    """Samples on slightly sloped rings (one row down every 1/slope columns), as a lidar's rings land."""
    h, w = depth.shape
    sparse = np.zeros_like(depth)
    for r0 in range(2, h, ring_step):
        for c in range(0, w, col_step):
            r = int(round(r0 + slope * c)) % h
            sparse[r, c] = depth[r, c]
    return sparse


def test_a_plane_sampled_on_rings_is_interpolated_exactly_and_extended_below_as_a_plane():
    h, w = 120, 200
    truth = _plane_depth(h, w)
    assert truth.min() > 0
    sparse = _ring_samples(truth)
    sparse[80:] = 0  # the lidar sees only the top two thirds; the floor below is extended
    dense, conf = complete_rings(sparse, None)
    rel = np.abs(dense - truth) / truth
    assert np.all(conf[sparse > 0] == MEASURED)
    np.testing.assert_array_equal(dense[sparse > 0], sparse[sparse > 0])
    assert np.median(rel[10:75]) < 0.005  # between rings: linear interpolation of a smooth plane
    # below the samples: the plane continued (its slope read from depths interpolated between rings, so not exact)
    assert np.percentile(rel[90:], 95) < 0.03
    # the wrong reading, the last value copied down (what IP-Basic-style extension does), is far off there
    last = truth[np.flatnonzero((sparse > 0).any(1))[-1]]
    copied = np.broadcast_to(last, truth[90:].shape)
    assert np.median(np.abs(copied - truth[90:]) / truth[90:]) > 0.1


def test_along_a_ring_values_are_the_linear_interpolation_of_the_two_neighbours():
    sparse = np.zeros((9, 40), np.float32)
    sparse[4, 5], sparse[4, 15] = 4.0, 6.0  # one ring, a 10-pixel gap (within the default 14)
    dense, conf = complete_rings(sparse)
    np.testing.assert_allclose(dense[4, 5:16], np.linspace(4.0, 6.0, 11), rtol=1e-6)
    assert np.all(conf[4, 6:15] == ALONG_RING)
    assert np.all(conf[0] == EXTENDED)
    # a gap wider than along_gap_px is not bridged along the ring
    wide = np.zeros((9, 60), np.float32)
    wide[4, 5], wide[4, 40] = 4.0, 6.0
    _, conf_wide = complete_rings(wide)
    assert np.all(conf_wide[4, 12:34] != ALONG_RING)


def test_rings_threads_do_not_change_the_result():
    rng = np.random.default_rng(3)
    depth = (5 + 20 * rng.random((300, 400))).astype(np.float32)
    sparse = _ring_samples(depth, ring_step=5, col_step=2, slope=0.03)
    one = complete_rings(sparse, None, threads=1)
    two = complete_rings(sparse, None, threads=3)
    np.testing.assert_array_equal(one[0], two[0])
    np.testing.assert_array_equal(one[1], two[1])


def test_rings_bad_input():
    s = np.zeros((10, 12), np.float32)
    out, conf = complete_rings(s)
    assert not out.any() and np.all(conf == EXTENDED)
    s[2, 3] = np.nan
    s[5, 5] = -1
    s[7, 7] = 3.0
    out, _ = complete_rings(s)
    assert np.all(np.isfinite(out)) and np.allclose(out, 3.0)
    with pytest.raises(ValueError, match=r"\(H, W, 3\) uint8"):
        complete(s, np.zeros((10, 13, 3), np.uint8), method="rings")


def test_hdl64_rings_on_a_real_scan(data_dir):
    pts = ev._read_velodyne(data_dir / "kitti" / "object" / "velodyne" / "000000.bin")
    rings = ev.hdl64_rings(pts)
    assert rings.min() == 0 and rings.max() == 63
    elev = np.degrees(np.arctan2(pts[:, 2], np.hypot(pts[:, 0], pts[:, 1])))
    med = np.array([np.median(elev[rings == k]) for k in range(64)])
    # the HDL-64E's lasers from +2 deg down to -24.9 deg: ring medians fall with the index
    assert med[0] > 0 and med[-1] < -20
    assert np.mean(np.diff(med) < 0) > 0.9
    half = ev.keep_every_other_ring(pts)
    assert 0.4 < len(half) / len(pts) < 0.6
    # the elevation fallback (points out of sensor order) finds the same rings for most points
    shuffled = np.random.default_rng(0).permutation(len(pts))
    by_elev = ev.hdl64_rings(pts[shuffled])
    assert np.mean(np.abs(by_elev.astype(int) - rings[shuffled]) <= 2) > 0.8


def _linear_at(case):
    v, u = np.nonzero(case.sparse > 0)
    est = griddata((v, u), case.sparse[v, u], (case.rows, case.cols), method="linear")
    bad = ~np.isfinite(est)
    est[bad] = griddata((v, u), case.sparse[v, u], (case.rows[bad], case.cols[bad]), method="nearest")
    return est


def _rmse_mae(est, truth):
    e = est - truth
    return float(np.sqrt(np.mean(e**2))), float(np.mean(np.abs(e)))


@pytest.mark.data
@pytest.mark.parametrize(
    "make",
    [
        lambda d: ev.kitti_object_case(d, "000001", 64),  # validation: not used to choose the parameters
        lambda d: ev.kitti_sequence_case(d, "000009", 64),
    ],
    ids=["object-000001", "sequence-000009"],
)
def test_rings_beats_ipbasic_on_held_out_64_beam_points(data_dir, make):
    case = make(data_dir)
    assert case.role == "validation"
    rings = _rmse_mae(complete(case.sparse, case.image, method="rings")[case.rows, case.cols], case.truth_m)
    ipb = _rmse_mae(complete(case.sparse, method="ipbasic")[case.rows, case.cols], case.truth_m)
    # measured: object 000001 rings 0.90 / 0.22 m, IP-Basic 1.15 / 0.37 m
    assert rings[0] < ipb[0] and rings[1] < ipb[1]


@pytest.mark.data
@pytest.mark.parametrize(
    "make",
    [lambda d: ev.kitti_object_case(d, "000001", 32), lambda d: ev.kitti_sequence_case(d, "000005", 32)],
    ids=["object-000001", "sequence-000005"],
)
def test_rings_beats_linear_interpolation_on_held_out_32_beam_points(data_dir, make):
    case = make(data_dir)
    assert (case.sparse > 0).sum() < 10_000  # half the rings of a 64-beam scan in the camera
    rings = _rmse_mae(complete(case.sparse, case.image, method="rings")[case.rows, case.cols], case.truth_m)
    lin = _rmse_mae(_linear_at(case), case.truth_m)
    # measured: object 000001 rings 0.75 / 0.19 m, linear 0.76 / 0.22 m; sequence 000005 1.01 / 0.22 vs 1.27 / 0.34
    assert rings[0] < lin[0] and rings[1] < lin[1]


def test_middlebury_case_and_measure_agree_with_a_direct_computation():
    case = ev.middlebury_case()
    res = ev.measure(case, ("rings", "ipbasic"), repeat=1)
    dense = complete(case.sparse, case.image, method="ipbasic")
    disp = ev.MB_F_PX * ev.MB_BASELINE_M / dense[case.rows, case.cols] - ev.MB_DOFFS_PX
    true = ev.MB_F_PX * ev.MB_BASELINE_M / case.truth_m - ev.MB_DOFFS_PX
    assert res["ipbasic"]["rmse_px"] == pytest.approx(float(np.sqrt(np.mean((disp - true) ** 2))), rel=1e-6)
    # measured: rings 2.27 px, IP-Basic 2.30 px (guided, the default, 1.91 px)
    assert res["rings"]["rmse_px"] < res["ipbasic"]["rmse_px"]


def test_eval_depth_command(tmp_path, monkeypatch):
    from typer.testing import CliRunner

    from teleview.cli.main import app

    monkeypatch.setenv("TELEVIEW_DATA", str(tmp_path / "none"))
    runner = CliRunner()
    bad = runner.invoke(app, ["eval", "depth", "--methods", "rings,bogus", "--out", str(tmp_path / "x.json")])
    assert bad.exit_code == 2 and "unknown method bogus" in bad.output
    nodata = runner.invoke(app, ["eval", "depth", "--data", str(tmp_path), "--out", str(tmp_path / "y.json")])
    assert nodata.exit_code == 2 and "no KITTI lidar" in nodata.output
    out = tmp_path / "depth.json"
    ok = runner.invoke(
        app, ["eval", "depth", "--methods", "rings,ipbasic", "--no-sim", "--repeat", "1", "--out", str(out)]
    )
    assert ok.exit_code == 0, ok.output
    result = json.loads(out.read_text())
    assert list(result["cases"]) == ["middlebury-motorcycle"]
    assert set(result["cases"]["middlebury-motorcycle"]["results"]) == {"rings", "ipbasic"}
    assert "middlebury-motorcycle" in ok.output
