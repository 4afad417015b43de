"""The per-ray temporal lidar filter: less oscillation, fewer drop-outs, no lag, no latency, bad input.

Oracles: synthetic rays with known true ranges, and the simulator's exact scans (``lidar_truth``). The thesis
(Paper VI, Table 5.1) reports 0.076 m average amplitude unfiltered, 0.039 m filtered (-49 %); the issue asks for
-70 % and -80 % missing on the sim's motionless sequence.
"""

from __future__ import annotations

import numpy as np
import pytest

from teleview.depth import TemporalFilter, TemporalFilterConfig, oscillation_amplitude, range_image
from teleview.sensors import Scan

B, C = 16, 128


def _dirs():
    el = np.radians(np.linspace(10, -10, B))[:, None]
    az = (np.arange(C)[None, :] + 0.5) / C * 2 * np.pi
    return np.stack(np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1)


def _scan(ranges, seq, keep=None):
    bb, cc = np.mgrid[0:B, 0:C]
    keep = np.isfinite(ranges) if keep is None else keep & np.isfinite(ranges)
    pts = (_dirs() * ranges[..., None])[keep]
    return Scan(pts, "lidar", seq * 100_000_000, seq, beam=bb[keep], column=cc[keep])


def test_static_oscillation_and_dropouts_are_reduced(rng):
    truth = rng.uniform(2, 30, (B, C))
    f = TemporalFilter(B, C)
    raw, out = [], []
    for k in range(40):
        noisy = truth + rng.normal(0, 0.015, (B, C))
        keep = rng.random((B, C)) > 0.1  # 10 % drop-outs, independent per scan
        s = _scan(noisy, k, keep)
        raw.append(range_image(s, B, C))
        out.append(range_image(f.update(s).scan, B, C))
    raw, out = np.array(raw)[10:], np.array(out)[10:]  # after a one-second warm-up at 10 Hz
    a, b = oscillation_amplitude(raw, True), oscillation_amplitude(out, True)
    assert b["average"] < 0.3 * a["average"]
    assert b["median"] < 0.3 * a["median"]
    assert b["missing_share"] < 0.2 * a["missing_share"]
    # the filtered ranges converge to the truth, not to some other value
    assert np.nanmedian(np.abs(out[-1] - truth)) < 0.005


def test_a_jump_is_followed_in_the_same_scan():
    truth = np.full((B, C), 10.0)
    f = TemporalFilter(B, C)
    for k in range(10):
        f.update(_scan(truth + 0.01 * (-1) ** k, k))
    moved = truth.copy()
    moved[:, :20] = 4.0  # a person steps into 20 columns
    got = range_image(f.update(_scan(moved, 10)).scan, B, C)
    np.testing.assert_allclose(got[:, :20], 4.0, atol=1e-5)  # no lag: the new range at once
    np.testing.assert_allclose(got[:, 20:], 10.0, atol=0.01)


def test_slow_motion_along_the_ray_is_followed():
    # 0.7 m/s (slowest walking speed in the sim) at 10 Hz: 0.07 m per scan, below the jump threshold
    f = TemporalFilter(B, C)
    errors = []
    for k in range(30):
        r = np.full((B, C), 20.0 - (0.07 * (k - 10) if k > 10 else 0.0))
        got = range_image(f.update(_scan(r, k)).scan, B, C)
        if k > 10:
            errors.append(np.abs(got - r).max())
    assert max(errors) <= TemporalFilterConfig().jump_m + 1e-6
    assert np.median(errors) < 0.08


def test_packets_of_columns_give_the_same_result_as_whole_scans(rng):
    truth = rng.uniform(2, 30, (B, C))
    whole, packets = TemporalFilter(B, C), TemporalFilter(B, C)
    for k in range(8):
        noisy = truth + rng.normal(0, 0.02, (B, C))
        s = _scan(noisy, k)
        a = range_image(whole.update(s).scan, B, C)
        b = np.full((B, C), np.nan)
        # the same scan in 16-column packets, each filtered as it arrives
        for c0 in range(0, C, 16):
            sub = np.full((B, C), np.nan)
            sub[:, c0 : c0 + 16] = noisy[:, c0 : c0 + 16]
            part = range_image(packets.update(_scan(sub, k)).scan, B, C)
            b[:, c0 : c0 + 16] = part[:, c0 : c0 + 16]
        if k == 0:
            continue
        np.testing.assert_allclose(a, b, atol=1e-5)


def test_bad_scans_do_not_raise():
    f = TemporalFilter(B, C)
    empty = f.update(Scan(np.zeros((0, 3), np.float32), "lidar", 0, 0))
    assert len(empty.scan) == 0 and empty.n_invalid == 0
    pts = np.array([[np.nan, 0, 0], [np.inf, 1, 1], [0, 0, 0], [5, 0, 0]], np.float32)
    res = f.update(Scan(pts, "lidar", 1, 1, beam=np.array([0, 1, 2, 3]), column=np.array([0, 0, 0, 0])))
    assert res.n_invalid == 3 and len(res.scan) == 1
    # indices out of range and no indices at all: passed through unfiltered, counted
    res = f.update(Scan(pts[3:], "lidar", 2, 2, beam=np.array([99]), column=np.array([0])))
    assert res.n_unindexed == 1 and len(res.scan) == 1
    no_idx = TemporalFilter(B, C).update(Scan(pts[3:], "lidar", 3, 3))
    assert no_idx.n_unindexed == 1
    np.testing.assert_allclose(no_idx.scan.points, pts[3:])


def test_oscillation_metric_by_hand():
    r = np.array([[1.0, 2.0, np.nan], [1.2, 2.0, 3.0], [1.1, 2.5, 3.5]])
    inc = oscillation_amplitude(r, include_missing=True)
    exc = oscillation_amplitude(r, include_missing=False)
    # per-ray peak-to-peak: 0.2, 0.5, 0.5 (ray 3 over its two returns)
    assert inc["average"] == pytest.approx(0.4) and inc["rays"] == 3 and inc["minimum"] == pytest.approx(0.2)
    assert exc["average"] == pytest.approx(0.35) and exc["rays"] == 2
    assert inc["missing_share"] == pytest.approx(1 / 9)


# -- on the simulator ------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sim():
    simmod = pytest.importorskip("teleview.sim")
    return simmod


def _run(drift, scans):
    lid = drift.rig.lidars["lidar"]
    f = TemporalFilter.for_lidar(lid)
    raw, out, truth = [], [], []
    for k in range(scans):
        s = drift.lidar_scan(k)
        raw.append(range_image(s, lid.beams, lid.columns))
        out.append(range_image(f.update(s).scan, lid.beams, lid.columns))
        truth.append(range_image(drift.lidar_truth(k), lid.beams, lid.columns))
    return np.array(raw), np.array(out), np.array(truth)


def test_sim_motionless_sequence(sim):
    drift = sim.MineDrift(
        sim.SimConfig(seed=0, movers=(), boom=None).with_lidar(columns=256).with_camera_size(160, 90)
    )
    raw, out, _ = _run(drift, 30)
    # measured (30 scans of 64 x 256, after 1 s): raw average 0.074 m (thesis 0.076), filtered about 0.012 m (-84 %);
    # over all scans including the first second the reduction is about half (the first return is raw).
    for include in (False, True):
        a, b = oscillation_amplitude(raw[10:], include), oscillation_amplitude(out[10:], include)
        assert b["average"] <= 0.3 * a["average"], (include, a, b)
        assert b["median"] <= 0.3 * a["median"], (include, a, b)
    a, b = oscillation_amplitude(raw[10:], True), oscillation_amplitude(out[10:], True)
    assert b["missing_share"] <= 0.2 * a["missing_share"]


def test_sim_moving_objects_get_no_extra_error(sim):
    drift = sim.MineDrift(sim.SimConfig(seed=0, boom=None).with_lidar(columns=256).with_camera_size(160, 90))
    raw, out, truth = _run(drift, 30)
    moving = np.zeros_like(truth, bool)
    moving[1:] = np.abs(truth[1:] - truth[:-1]) > 0.05  # rays whose true range changed since the last scan
    moving[:10] = False
    sel = moving & np.isfinite(raw) & np.isfinite(out) & np.isfinite(truth)
    assert sel.sum() > 100
    e_raw, e_out = np.abs(raw - truth)[sel], np.abs(out - truth)[sel]
    # measured: raw 0.023 m, filtered 0.025 m mean; the noise itself is about 0.02 m
    assert e_out.mean() <= e_raw.mean() + 0.005
    assert np.percentile(e_out, 95) <= np.percentile(e_raw, 95) + 0.01


def _same_filtered(a, b):
    """Two FilteredScans are identical: every point, time, intensity, index, flag and count."""
    for name in ("points", "time_ns", "intensity", "beam", "column"):
        np.testing.assert_array_equal(getattr(a.scan, name), getattr(b.scan, name), err_msg=name)
    np.testing.assert_array_equal(a.filled, b.filled)
    assert (a.n_invalid, a.n_unindexed, a.n_reset, a.n_filled) == (
        b.n_invalid,
        b.n_unindexed,
        b.n_reset,
        b.n_filled,
    )


def test_fused_kernel_is_the_numpy_reference(rng):
    """TemporalFilter.update (one numba pass) against update_reference (the NumPy form, the first
    implementation): bit-identical output and state over whole scans with drop-outs, motion, NaN and inf points,
    points without indices, and packets of columns."""
    fast, ref = TemporalFilter(B, C), TemporalFilter(B, C)
    truth = rng.uniform(2, 30, (B, C))
    bb, cc = np.mgrid[0:B, 0:C]
    for k in range(30):
        ranges = truth + rng.normal(0, 0.03, (B, C))
        ranges[:, (k * 4) % C : (k * 4) % C + 6] -= 1.5  # something moving through the columns
        keep = rng.random((B, C)) > 0.15
        pts = (_dirs() * ranges[..., None])[keep].astype(np.float32)
        beam, col = bb[keep].copy(), cc[keep].copy()
        pts[rng.random(len(pts)) < 0.02] = np.nan
        pts[rng.random(len(pts)) < 0.01, 1] = np.inf
        beam[rng.random(len(beam)) < 0.02] = B + 3  # not indexable: passed through
        intensity = rng.random(len(pts)).astype(np.float32)
        t = k * 100_000_000 + rng.integers(0, 100_000_000, len(pts))
        if k % 3 == 2:  # this scan arrives as four packets of columns
            for q in range(4):
                sel = (col >= q * C // 4) & (col < (q + 1) * C // 4)
                s = Scan(
                    pts[sel],
                    "lidar",
                    k * 100_000_000,
                    k,
                    intensity=intensity[sel],
                    time_ns=t[sel],
                    beam=beam[sel],
                    column=col[sel],
                )
                _same_filtered(fast.update(s), ref.update_reference(s))
        else:
            s = Scan(pts, "lidar", k * 100_000_000, k, intensity=intensity, time_ns=t, beam=beam, column=col)
            _same_filtered(fast.update(s), ref.update_reference(s))
    for name in ("_est", "_count", "_last_seen", "_trend", "_dir", "_time", "_capture", "_intensity"):
        np.testing.assert_array_equal(getattr(fast, name), getattr(ref, name), err_msg=name)
    empty = Scan(np.zeros((0, 3), np.float32), "lidar", 31 * 100_000_000, 31)
    _same_filtered(fast.update(empty), ref.update_reference(empty))
