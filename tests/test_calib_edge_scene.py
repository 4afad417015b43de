"""The targetless camera-lidar refinement against exact truth: a synthetic street (teleview.calibration.edge_scene)
seen by a KITTI-like camera and a 64-ring lidar, with a thin beam and with a wide one. Oracles: the simulator's
camera_from_lidar and its lidar geometry (64 lasers, each ring one elevation), and the edge-offset model of
``lidar_depth_edges`` (the true edge lies, on average, 0.5 - b / step of the way from the near ray to the far one)."""

from __future__ import annotations

import numpy as np
import pytest

from teleview.calibration.edge_scene import KITTI_LIKE_CAMERA_FROM_LIDAR, edge_scene, render_edge_frame
from teleview.calibration.lidar_camera import (
    DEFAULT_EDGE_FRACTIONS,
    DEFAULT_SCHEDULE,
    _distance_stacks,
    equal_axis_perturbations,
    lidar_depth_edges,
    pose_errors_by_axis,
    profile_edge_offset,
    refine_lidar_by_edges,
    refine_lidar_with_restarts,
    scan_rings,
)

STEP_RAD = np.radians(0.18)  # the simulated lidar's azimuth step
WIDE_BEAM_RAD = (
    1.5e-3  # beam half-width of the wide-beam street: 0.48 of a step, so the model's offset is 0.02
)
SCENES = (0, 1, 2, 3)


@pytest.fixture(scope="module")
def thin_beam():
    return [render_edge_frame(edge_scene(s), seed=100 + s) for s in SCENES]


@pytest.fixture(scope="module")
def wide_beam():
    return [render_edge_frame(edge_scene(s), seed=100 + s, beam_halfwidth_rad=WIDE_BEAM_RAD) for s in SCENES]


# Each street's edge-distance maps (one per strong-edge threshold), computed once for every refinement of it here:
# the maps refine_lidar_by_edges computes itself (capped where its coarsest scale stops seeing), so that each
# refinement below is the one it would run on its own.
@pytest.fixture(scope="module")
def thin_distances(thin_beam):
    return _distance_stacks(thin_beam, DEFAULT_EDGE_FRACTIONS, DEFAULT_SCHEDULE)


@pytest.fixture(scope="module")
def wide_distances(wide_beam):
    return _distance_stacks(wide_beam, DEFAULT_EDGE_FRACTIONS, DEFAULT_SCHEDULE)


def _elevation(p):
    return np.arctan2(p[:, 2], np.linalg.norm(p[:, :2], axis=1))


def test_scan_rings_split_the_sweeps_of_a_kitti_ordered_scan(thin_beam):
    """Each ring is one laser: 64 rings, each of a single elevation (the simulator casts every ring at one), in
    either sweep sense; the old split (azimuth jumping back by more than pi) found no ring boundary at all in
    this order, so the last point of a ring and the first of the next counted as neighbours."""
    pts = thin_beam[0].points_in_lidar
    for p in (pts, pts * np.array([1.0, -1.0, 1.0, 1.0])):  # the mirror image sweeps clockwise
        ring = scan_rings(p)
        assert ring.min() == 1 and ring.max() == 64
        el = _elevation(p)
        for k in range(1, 65):
            assert np.ptp(el[ring == k]) < 1e-9, k
        assert np.all(np.diff([np.median(el[ring == k]) for k in range(1, 65)]) < 0)  # top laser first
    az = np.arctan2(pts[:, 1], pts[:, 0])
    assert not np.any(np.diff(az) > np.pi)  # what the old split looked for


@pytest.mark.data
def test_scan_rings_on_real_kitti_scans(data_dir):
    """KITTI's HDL-64E has 64 lasers; its scans come ring after ring from the top laser down (elevations +2 to
    -24.8 degrees in the sensor's specification)."""
    for stem in ("000000", "000001"):
        p = np.fromfile(data_dir / "kitti" / "object" / "velodyne" / f"{stem}.bin", np.float32).reshape(-1, 4)
        ring = scan_rings(p[:, :3].astype(np.float64))
        assert ring.max() == 64
        med = np.degrees([np.median(_elevation(p[ring == k])) for k in range(1, 65)])
        assert np.all(np.diff(med) < 0) and 1.5 < med[0] < 3.5 and -25 < med[-1] < -22.5


def _ends(frames, offset, distances):
    out = []
    for p in equal_axis_perturbations(4, seed=7):
        est, _ = refine_lidar_by_edges(
            frames, p @ KITTI_LIKE_CAMERA_FROM_LIDAR, edge_offset=offset, distances=distances
        )
        et, er = pose_errors_by_axis(est, KITTI_LIKE_CAMERA_FROM_LIDAR)
        out.append(np.concatenate([et * 100, er]))
    return np.array(out)


@pytest.mark.slow
def test_thin_beam_edges_are_unbiased_halfway_across_the_gap(thin_beam, thin_distances):
    """With a thin beam the true edge lies anywhere between the near ray and the far one: halfway across (offset
    0.5) the refinement lands within 1.2 cm and 0.1 degree of the truth from 5 cm / 1 degree starts, while the near
    points themselves (offset 0) narrow every silhouette by half a step and pull the lidar forward by over 1.5 cm
    (measured, calib.json lidar_synthetic: 0.48 cm against z -2.3 cm)."""
    half = _ends(thin_beam, 0.5, thin_distances)
    assert np.all(np.linalg.norm(half[:, :3], axis=1) < 1.2)
    assert np.all(np.linalg.norm(half[:, 3:], axis=1) < 0.1)
    near = _ends(thin_beam, 0.0, thin_distances)
    assert np.all(near[:, 2] < -1.5)


@pytest.mark.slow
def test_wide_beam_edges_are_unbiased_at_the_near_point(wide_beam, wide_distances):
    """A beam half a step wide widens each near silhouette by half a step, which cancels the half step the near
    point sits inside it: offset 0.5 - b / step = 0.02, and the near points land within 1 cm and 0.1 degree
    (measured 0.29 cm); the thin-beam offset 0.5 now pushes the lidar back by over 1.5 cm (measured z +2.8 cm)."""
    near = _ends(wide_beam, 0.0, wide_distances)
    assert np.all(np.linalg.norm(near[:, :3], axis=1) < 1.0)
    assert np.all(np.linalg.norm(near[:, 3:], axis=1) < 0.1)
    half = _ends(wide_beam, 0.5, wide_distances)
    assert np.all(half[:, 2] > 1.5)


@pytest.mark.slow
@pytest.mark.parametrize(("beam", "expected"), [("thin", 0.5), ("wide", 0.5 - WIDE_BEAM_RAD / STEP_RAD)])
def test_profile_finds_the_beams_edge_offset(beam, expected, request):
    """Profiling the alignment cost over the edge offset finds the model's offset for each beam within one grid
    step (0.125): 0.5 for the thin beam, 0.02 for the wide one."""
    frames = request.getfixturevalue(f"{beam}_beam")
    distances = request.getfixturevalue(f"{beam}_distances")
    start = equal_axis_perturbations(1, seed=7)[0] @ KITTI_LIKE_CAMERA_FROM_LIDAR
    seen = []
    best, est, _, rows = profile_edge_offset(frames, start, progress=seen.append, distances=distances)
    assert abs(best - expected) <= 0.125
    assert seen == rows and len(rows) == 11
    assert min(r["cost"] for r in rows) == next(r["cost"] for r in rows if r["offset"] == best)
    et, _ = pose_errors_by_axis(est, KITTI_LIKE_CAMERA_FROM_LIDAR)
    assert np.linalg.norm(et) < 0.012


def test_edge_offset_moves_edge_points_across_the_gap(thin_beam):
    """Offset 1 puts each edge point on the far neighbour's ray at the near point's range (geometry by hand)."""
    pts = thin_beam[0].points_in_lidar
    near, w0 = lidar_depth_edges(pts)
    far, w1 = lidar_depth_edges(pts, edge_offset=1.0)
    assert np.array_equal(w0, w1) and len(near) > 100
    assert np.allclose(np.linalg.norm(far, axis=1), np.linalg.norm(near, axis=1))
    # the moved point's azimuth is one step (0.18 degrees) from the near point's
    daz = np.angle(np.exp(1j * (np.arctan2(far[:, 1], far[:, 0]) - np.arctan2(near[:, 1], near[:, 0]))))
    assert np.allclose(np.abs(daz), STEP_RAD, atol=1e-9)


def test_restarts_on_the_street_all_end_in_one_minimum(thin_beam, thin_distances):
    """Four scenes pin the extrinsics down: from the start and 4 restarts 5 cm / 1 degree around it every end lies
    within 1.2 cm and 0.1 degree of the simulator's truth (the oracle), the ends spread less than 0.3 cm and
    0.03 degree on every axis (measured 0.21 cm, 0.016 degree; on the two KITTI frames 0.08 cm, see
    test_calib_lidar), and the kept end is the cheapest, each end exactly what a refinement from its start gives."""
    start = equal_axis_perturbations(1, seed=7)[0] @ KITTI_LIKE_CAMERA_FROM_LIDAR
    distances = thin_distances
    seen = []
    est, info = refine_lidar_with_restarts(
        thin_beam, start, restarts=4, edge_offset=0.5, distances=distances, progress=seen.append
    )
    assert len(info["ends"]) == len(seen) == 5 and all(e["equal"] for e in info["ends"])
    for e in info["ends"]:
        et, er = pose_errors_by_axis(e["camera_from_lidar"], KITTI_LIKE_CAMERA_FROM_LIDAR)
        assert np.linalg.norm(et) < 0.012 and np.linalg.norm(er) < 0.1
    assert np.all(info["spread_translation_m"] < 0.003) and np.all(info["spread_rotation_deg"] < 0.03)
    assert info["cost"] == min(e["cost"] for e in info["ends"])
    restart = equal_axis_perturbations(4, seed=7)[2] @ start
    direct, _ = refine_lidar_by_edges(thin_beam, restart, edge_offset=0.5, distances=distances)
    assert np.allclose(info["ends"][3]["camera_from_lidar"], direct, atol=1e-12)
    with pytest.raises(ValueError, match="restarts must be 0 or more"):
        refine_lidar_with_restarts(thin_beam, start, restarts=-1)
