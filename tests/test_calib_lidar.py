"""Camera-lidar extrinsics. Oracles: a synthetic board scene with known camera_from_lidar (planes), and the KITTI
calibration of the real frames in ../shared/data (its Tr_velo_to_cam, through teleview.rig.kitti)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from teleview.calibration.lidar_camera import (
    EdgeFrame,
    _perturb,
    calibrate_lidar_from_planes,
    edge_alignment_score,
    fit_plane_ransac,
    image_edge_field,
    lidar_depth_edges,
    pose_difference,
)
from teleview.geometry import (
    CAMERA_FROM_LIDAR_AXES,
    as_transform,
    invert,
    rotation_x,
    rotation_y,
    transform_points,
)


def _board_scene(rng, n_views=5, noise_m=0.005):
    """Board placements in front of a camera; the lidar sees the board's surface (plus noise and some floor)."""
    camera_from_lidar = (
        as_transform(rotation_y(np.radians(2.0)) @ rotation_x(np.radians(-1.0)), [0.05, -0.12, -0.08])
        @ CAMERA_FROM_LIDAR_AXES
    )
    lidar_from_camera = invert(camera_from_lidar)
    poses, clouds = [], []
    for _ in range(n_views):
        r = rotation_x(np.radians(rng.uniform(-35, 35))) @ rotation_y(np.radians(rng.uniform(-35, 35)))
        cam_from_board = as_transform(r, [rng.uniform(-0.5, 0.5), rng.uniform(-0.3, 0.3), rng.uniform(2, 4)])
        uv = rng.uniform(0, 0.8, size=(300, 2))
        on_board = np.column_stack([uv, np.zeros(len(uv))])
        pts_cam = transform_points(cam_from_board, on_board) + rng.normal(0, noise_m, (len(uv), 3))
        floor = np.column_stack([rng.uniform(-3, 3, 60), np.full(60, 1.5), rng.uniform(1, 6, 60)])
        poses.append(cam_from_board)
        clouds.append(transform_points(lidar_from_camera, np.vstack([pts_cam, floor])))
    return camera_from_lidar, poses, clouds


def test_board_planes_recover_camera_from_lidar(rng):
    truth, poses, clouds = _board_scene(rng)
    on_board = []
    for c in clouds:
        _, _, inl = fit_plane_ransac(c, threshold_m=0.02)
        on_board.append(c[inl])
        assert inl.sum() >= 290  # the board, not the floor
    est, resid = calibrate_lidar_from_planes(poses, on_board)
    dt, dr = pose_difference(est, truth)
    # 5 mm lidar noise on 5 x 300 points: millimetre and hundredth-of-a-degree recovery
    assert dt < 3e-3 and dr < 0.05
    assert np.sqrt(np.mean(resid**2)) < 0.007


def test_board_planes_need_three_orientations(rng):
    _, poses, clouds = _board_scene(rng, n_views=2)
    with pytest.raises(ValueError, match="at least 3 board orientations"):
        calibrate_lidar_from_planes(poses, clouds)
    with pytest.raises(ValueError, match="2 board poses but 1"):
        calibrate_lidar_from_planes(poses, clouds[:1])


@pytest.mark.data
def test_kitti_edge_alignment_peaks_at_the_kitti_calibration(data_dir):
    """On real KITTI frames, the edge-alignment score is highest at the published extrinsics along each rotation
    axis (0.5 degree steps) and falls off on both sides: the objective the targetless refinement climbs."""
    from teleview.rig.kitti import kitti_object_rig

    root = data_dir / "kitti" / "object"
    rig = kitti_object_rig(root / "calib" / "000000.txt")
    truth = rig.camera_from_lidar("cam2", "velodyne")
    img = cv2.cvtColor(cv2.imread(str(root / "image_2" / "000000.png")), cv2.COLOR_BGR2RGB)
    pts = np.fromfile(root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    frames = [EdgeFrame(rig.camera("cam2"), img, pts)]
    edges = [lidar_depth_edges(pts)]
    assert len(edges[0][0]) > 2000
    fields = [image_edge_field(img, 3.0)]
    for axis in range(3):
        scores = []
        for step_deg in (-1.0, -0.5, 0.0, 0.5, 1.0):
            x = np.zeros(6)
            x[axis] = np.radians(step_deg)
            scores.append(edge_alignment_score(_perturb(truth, x), frames, fields, edges))
        assert int(np.argmax(scores)) == 2, (axis, scores)
        assert scores[2] > 1.03 * max(scores[0], scores[4])  # measured: 4.7 % (roll) to 20 %


def _kitti_frames(data_dir):
    """Both KITTI object frames (all the camera+lidar frames in ../shared/data) as one joint problem. The frames
    come from drives with different calibrations: frame 1's scan is expressed in a lidar frame consistent with
    frame 0's extrinsics, so one camera_from_lidar (frame 0's published one, the oracle) holds for both."""
    from teleview.calibration.lidar_camera import EdgeFrame
    from teleview.rig.kitti import kitti_object_rig

    root = data_dir / "kitti" / "object"
    frames, ref = [], None
    for stem in ("000000", "000001"):
        rig = kitti_object_rig(root / "calib" / f"{stem}.txt")
        t = rig.camera_from_lidar("cam2", "velodyne")
        ref = t if ref is None else ref
        img = cv2.cvtColor(cv2.imread(str(root / "image_2" / f"{stem}.png")), cv2.COLOR_BGR2RGB)
        pts = np.fromfile(root / "velodyne" / f"{stem}.bin", np.float32).reshape(-1, 4)[:, :3]
        frames.append(
            EdgeFrame(rig.camera("cam2"), img, transform_points(invert(ref) @ t, pts.astype(float)))
        )
    return frames, ref


@pytest.fixture(scope="module")
def kitti_distances(data_dir):
    """Both KITTI frames (``_kitti_frames``) with their edge-distance maps at the default strong-edge thresholds,
    computed once for the tests that refine on them: (frames, published camera_from_lidar, maps). The maps are the
    ones refine_lidar_by_edges computes itself (capped where its coarsest scale stops seeing), so that each
    refinement is the one it would run on its own."""
    from teleview.calibration.lidar_camera import DEFAULT_EDGE_FRACTIONS, DEFAULT_SCHEDULE, _distance_stacks

    frames, ref = _kitti_frames(data_dir)
    return frames, ref, _distance_stacks(frames, DEFAULT_EDGE_FRACTIONS, DEFAULT_SCHEDULE)


@pytest.mark.data
def test_kitti_refinement_from_every_seeded_perturbation(kitti_distances):
    """The issue's goal: from each of 8 fixed 5 cm / 1 degree perturbations (``equal_axis_perturbations``) of the
    published KITTI extrinsics (the oracle), the joint two-frame refinement comes back within 2 cm and 0.3 degrees,
    and closer than the perturbation on every translation and rotation axis.

    Measured (benchmarks/results/calib.json, lidar.equal_axis): 1.89-1.94 cm (median 1.92) and 0.12 degrees, all
    at about (-1.5, 0.7, 0.95) cm. The margin under 2 cm is small and rests on the range of strong-edge thresholds
    averaged over: calib.json lidar.threshold_ranges lists every range tried (1.5-2.3 cm). On the single 6 % threshold (the baseline, lidar.baseline_single_threshold)
    the ends fell into two optima, 1.82-2.44 cm, 6 of 8 under 2 cm."""
    from teleview.calibration.lidar_camera import (
        equal_axis_perturbations,
        pose_errors_by_axis,
        refine_lidar_by_edges,
    )

    frames, ref, distances = kitti_distances
    perturbations = equal_axis_perturbations(8, seed=7)
    # the set is what its docstring says: 5 cm and 1 degree, 2.89 cm and 0.577 degrees on every axis
    for p in perturbations:
        dt, dr = pose_errors_by_axis(p, np.eye(4))
        assert np.allclose(np.abs(dt), 0.05 / np.sqrt(3)) and np.allclose(np.abs(dr), 1 / np.sqrt(3))
    for p in perturbations:
        start = p @ ref
        est, info = refine_lidar_by_edges(frames, start, distances=distances)
        err_t, err_r = pose_errors_by_axis(est, ref)
        start_t, start_r = pose_errors_by_axis(start, ref)
        assert np.all(np.abs(err_t) < np.abs(start_t)), (err_t, start_t)
        assert np.all(np.abs(err_r) < np.abs(start_r)), (err_r, start_r)
        assert np.linalg.norm(err_r) < 0.3
        assert abs(err_t[1]) < 0.01  # vertical
        assert np.linalg.norm(err_t) < 0.02, err_t
        assert info["final_score"] > info["start_score"]


@pytest.mark.data
def test_averaging_the_thresholds_merges_the_two_kitti_optima(kitti_distances):
    """From KITTI's published extrinsics (the oracle) and 8 restarts 5 cm / 1 degree around it. On the single 6 %
    threshold (the baseline) the ends fall into the two optima of the lateral/yaw valley: equally cheap, their
    lateral spread over 0.8 cm (measured 1.29 cm) and yaw spread over 0.04 degree (0.067). On the default range of
    thresholds they are one: lateral spread under 0.3 cm (measured 0.08 cm), and every end within 2 cm and
    0.3 degree. The kept end is the cheapest; each end is what a refinement from its own start gives."""
    from teleview.calibration.lidar_camera import (
        DEFAULT_SCHEDULE,
        _distance_stacks,
        equal_axis_perturbations,
        pose_errors_by_axis,
        refine_lidar_by_edges,
        refine_lidar_with_restarts,
    )

    frames, ref, distances = kitti_distances
    single = _distance_stacks(frames, 0.06, DEFAULT_SCHEDULE)
    _, base = refine_lidar_with_restarts(frames, ref, restarts=8, distances=single)
    assert all(e["equal"] for e in base["ends"])  # both optima cost the same within 0.1 % (measured 0.007 %)
    assert base["spread_translation_m"][0] > 0.008
    assert base["spread_rotation_deg"][1] > 0.04

    est, info = refine_lidar_with_restarts(frames, ref, restarts=8, distances=distances)
    assert all(e["equal"] for e in info["ends"])
    assert info["spread_translation_m"][0] < 0.003
    for e in info["ends"]:
        et, er = pose_errors_by_axis(e["camera_from_lidar"], ref)
        assert np.linalg.norm(et) < 0.02 and np.linalg.norm(er) < 0.3
    assert info["cost"] == min(e["cost"] for e in info["ends"])
    for k in (0, 5):
        s = ref if k == 0 else equal_axis_perturbations(8, seed=7)[k - 1] @ ref
        direct, _ = refine_lidar_by_edges(frames, s, distances=distances)
        assert np.allclose(info["ends"][k]["camera_from_lidar"], direct, atol=1e-12)


def test_the_averaged_cost_is_the_mean_of_the_single_threshold_costs():
    """The objective over K stacked edge-distance maps is, term by term (cost, J^T W J, J^T W r), the mean of the
    K single-map objectives (each the cost on one threshold, the code path of a single (H, W) map), on a synthetic
    street frame away from its truth."""
    from teleview.calibration.edge_scene import KITTI_LIKE_CAMERA_FROM_LIDAR, edge_scene, render_edge_frame
    from teleview.calibration.lidar_camera import _EdgeObjective, image_edge_distances

    frames = [render_edge_frame(edge_scene(s), seed=100 + s) for s in (0, 1)]
    edges = [lidar_depth_edges(f.points_in_lidar) for f in frames]
    fractions = (0.04, 0.07, 0.1)
    stacks = [image_edge_distances(f.image, fractions) for f in frames]
    assert stacks[0].shape == (3, *frames[0].image.shape[:2])
    assert not np.allclose(stacks[0][0], stacks[0][2])  # the thresholds do give different maps
    x = np.array([0.004, -0.003, 0.002, 0.02, -0.01, 0.03])
    for scale in (8.0, 1.0):
        both = _EdgeObjective(frames, edges, stacks, KITTI_LIKE_CAMERA_FROM_LIDAR)
        both.set_scale(scale)
        got = both.terms(x)
        singles = []
        for k in range(len(fractions)):
            one = _EdgeObjective(frames, edges, [st[k] for st in stacks], KITTI_LIKE_CAMERA_FROM_LIDAR)
            one.set_scale(scale)
            singles.append(one.terms(x))
        for i in range(3):
            want = np.mean([np.asarray(t[i]) for t in singles], axis=0)
            assert np.allclose(got[i], want, rtol=1e-10, atol=1e-9 * np.max(np.abs(want))), (scale, i)


def test_image_edge_distances_cap_and_refuse_bad_fractions():
    """A capped map equals the exact one clipped at the cap (the oracle: the uncapped k-d tree search); fractions
    outside (0, 1) are refused."""
    from teleview.calibration.lidar_camera import image_edge_distance, image_edge_distances

    img = np.zeros((120, 160), np.uint8)
    img[40:80, 50:90] = 200
    exact = image_edge_distance(img, 0.05)
    capped = image_edge_distances(img, (0.05,), max_px=10.0)
    assert capped.shape == (1, 120, 160)
    assert exact.max() > 30 and capped.max() == pytest.approx(10.0)
    assert np.allclose(capped[0], np.minimum(exact, 10.0))
    for bad in ((), (0.0,), (0.05, 1.0)):
        with pytest.raises(ValueError, match="edge fractions must lie in"):
            image_edge_distances(img, bad)


def test_refinement_rejects_no_frames_and_edgeless_scans():
    from teleview.calibration.lidar_camera import EdgeFrame, refine_lidar_by_edges
    from teleview.geometry import CameraModel

    with pytest.raises(ValueError, match="at least one frame"):
        refine_lidar_by_edges([], np.eye(4))
    cam = CameraModel("c", 64, 48, np.array([[50.0, 0, 32], [0, 50, 24], [0, 0, 1]]), np.zeros(5), np.eye(4))
    flat = np.column_stack([np.full(500, 10.0), np.linspace(-5, 5, 500), np.zeros(500)])  # one wall: no jumps
    with pytest.raises(ValueError, match="too few lidar depth edges"):
        refine_lidar_by_edges([EdgeFrame(cam, np.zeros((48, 64, 3), np.uint8), flat)], np.eye(4))


@pytest.mark.data
def test_a_coarse_stage_cannot_pull_the_published_calibration_away(data_dir):
    """Started at KITTI's published extrinsics (the oracle), frame 000000 alone: the 8 px rotation stage's minimum
    sits about 1 degree of roll off (clutter blurred into the coarse map), and before stages had to lower the
    finest map's cost it led the refinement 26 cm away. Now that stage is dropped and the result stays within
    5 cm and 0.3 degrees (measured 2.2 cm, 0.13 degrees: this frame's own fine optimum; the first four
    stages are dropped)."""
    from teleview.calibration.lidar_camera import pose_difference, refine_lidar_by_edges

    frames, ref = _kitti_frames(data_dir)
    est, info = refine_lidar_by_edges(frames[:1], ref)
    dt, dr = pose_difference(est, ref)
    assert dt < 0.05 and dr < 0.3, (dt, dr)
    assert info["stages"][0]["kept"] is False
    assert info["stages"][-1]["kept"] is True


@pytest.mark.parametrize("angle_deg", [0.0, 30.0, 45.0])
def test_image_edge_points_find_a_blurred_step_to_a_tenth_of_a_pixel(angle_deg):
    """A straight step edge at a known sub-pixel place (the oracle: the line u cos(a) + v sin(a) = c, rendered by
    area sampling on an 8x grid and blurred like a lens): the refined edge points lie within 0.15 px of the line
    (measured 0.05-0.12), where the Canny pixels themselves are 0.3-0.4 px off in RMS, all the same way along a
    straight edge; the distance map is the distance to the line."""
    from teleview.calibration.lidar_camera import image_edge_distance, image_edge_points

    a = np.radians(angle_deg)
    c = 40.3
    k = 8
    uu, vv = np.meshgrid((np.arange(96 * k) + 0.5) / k - 0.5, (np.arange(64 * k) + 0.5) / k - 0.5)
    fine = np.where(uu * np.cos(a) + vv * np.sin(a) < c, 60.0, 190.0)
    img = cv2.resize(fine, (96, 64), interpolation=cv2.INTER_AREA)
    img = np.clip(cv2.GaussianBlur(img, (0, 0), 0.8), 0, 255).astype(np.uint8)
    pts, shape = image_edge_points(img)
    assert shape == (64, 96)
    inner = (pts[:, 1] > 4) & (pts[:, 1] < 59) & (pts[:, 0] > 4) & (pts[:, 0] < 91)
    assert inner.sum() > 40
    off = pts[inner, 0] * np.cos(a) + pts[inner, 1] * np.sin(a) - c
    assert np.max(np.abs(off)) < 0.15, np.max(np.abs(off))
    g = cv2.GaussianBlur(img, (0, 0), 1.0)
    mag = np.hypot(cv2.Sobel(g, cv2.CV_32F, 1, 0), cv2.Sobel(g, cv2.CV_32F, 0, 1))
    hi = float(np.quantile(mag, 0.94))
    cv_, cu = np.nonzero(cv2.Canny(g, hi / 2, hi, L2gradient=True))
    keep = (cv_ > 4) & (cv_ < 59) & (cu > 4) & (cu < 91)
    canny_off = cu[keep] * np.cos(a) + cv_[keep] * np.sin(a) - c
    assert np.sqrt(np.mean(canny_off**2)) > 0.25  # what the refinement removes
    dist = image_edge_distance(img)
    v, u = np.mgrid[10:54, 20:60]
    assert np.allclose(dist[v, u], np.abs(u * np.cos(a) + v * np.sin(a) - c), atol=0.15)


def test_image_edge_points_on_an_image_with_more_edge_pixels_than_remap_takes():
    """1000 x 2400 px of vertical stripes 8 px wide, their edges at u = 8 j + 3.3 (the oracle, area-sampled on a
    4x grid and blurred): about 300,000 Canny pixels, more than the 32767 rows cv2.remap accepts (this used to
    raise). Every refined point lies within 0.15 px of its stripe edge."""
    from teleview.calibration.lidar_camera import image_edge_points

    k, h, w = 4, 1000, 2400
    u = (np.arange(w * k) + 0.5) / k - 0.5
    row = np.where(np.floor((u - 3.3) / 8) % 2 == 0, 60.0, 190.0)
    img = cv2.resize(np.tile(row, (8, 1)), (w, 8), interpolation=cv2.INTER_AREA)
    img = np.clip(cv2.GaussianBlur(np.tile(img[:1], (h, 1)), (0, 0), 0.8), 0, 255).astype(np.uint8)
    pts, _ = image_edge_points(img, edge_fraction=0.3)
    inner = (pts[:, 1] > 4) & (pts[:, 1] < h - 5) & (pts[:, 0] > 8) & (pts[:, 0] < w - 9)
    assert inner.sum() > 32767
    off = (pts[inner, 0] - 3.3 + 4) % 8 - 4  # to the nearest edge u = 8 j + 3.3
    assert np.max(np.abs(off)) < 0.15, np.max(np.abs(off))
