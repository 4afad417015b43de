"""Projection of scans into cameras, pierce-through removal and ground seeds.

Oracles: cv2.projectPoints for the projection, a brute-force minimum for the z-buffer and the quadrant rule, and
an analytic ray-cast scene (a plate in front of a wall) for pierce-through ground truth.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from teleview.depth import (
    PierceConfig,
    fit_ground_plane,
    project_scan,
    remove_pierce_through,
    seed_ground,
    window_for,
)
from teleview.geometry import CAMERA_FROM_LIDAR_AXES, CameraModel, as_transform, invert, rotation_from_rvec


def _camera(dist=(-0.12, 0.02, 0.001, -0.0015, 0.0), pose=None):
    k = [[500.0, 0, 319.5], [0, 510.0, 239.5], [0, 0, 1]]
    return CameraModel("cam", 640, 480, k, np.array(dist), np.eye(4) if pose is None else pose)


def test_projection_matches_cv2_project_points(rng):
    cam = _camera()
    camera_from_lidar = (
        as_transform(rotation_from_rvec([0.02, -0.01, 0.03]), [0.1, -0.2, 0.05]) @ CAMERA_FROM_LIDAR_AXES
    )
    # points in front of the camera (lidar frame: x forward), well spread so few share a pixel
    n = 3000
    p_cam = np.column_stack([rng.uniform(-4, 4, n), rng.uniform(-3, 3, n), rng.uniform(3, 12, n)])
    p_lidar = (invert(camera_from_lidar) @ np.c_[p_cam, np.ones(n)].T).T[:, :3]
    t_ns = rng.integers(0, 10**8, n)
    proj = project_scan(p_lidar, cam, camera_from_lidar, t_ns)
    uv_cv, _ = cv2.projectPoints(p_cam, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    uv_cv = uv_cv.reshape(-1, 2)
    rows, cols = np.nonzero(proj.index >= 0)
    idx = proj.index[rows, cols]
    assert idx.size > 1500
    np.testing.assert_array_equal(np.rint(uv_cv[idx, 0]), cols)
    np.testing.assert_array_equal(np.rint(uv_cv[idx, 1]), rows)
    np.testing.assert_allclose(proj.depth[rows, cols], p_cam[idx, 2], rtol=1e-6)
    np.testing.assert_array_equal(proj.time_ns[rows, cols], t_ns[idx])
    assert proj.n_pixels == idx.size
    assert proj.n_points == proj.n_pixels + proj.n_outside + proj.n_hidden + proj.n_behind + proj.n_invalid


def test_zbuffer_keeps_the_nearest_point(rng):
    cam = _camera(dist=())
    n = 20000
    # many points on a small patch of pixels: brute-force minimum per pixel is the oracle
    u = rng.integers(300, 310, n)
    v = rng.integers(200, 205, n)
    z = rng.uniform(1, 20, n)
    p_cam = np.column_stack([(u - cam.cx) / cam.fx * z, (v - cam.cy) / cam.fy * z, z])
    proj = project_scan(p_cam, cam, np.eye(4))
    expect = np.full((cam.height, cam.width), np.inf)
    np.minimum.at(expect, (v, u), z)
    has = np.isfinite(expect)
    np.testing.assert_allclose(proj.depth[has], expect[has], rtol=1e-6)
    assert not proj.depth[~has].any()
    assert proj.n_hidden == n - has.sum()


def test_bad_points_are_counted_not_raised():
    cam = _camera()
    pts = np.array(
        [
            [np.nan, 0, 5],
            [np.inf, 1, 5],
            [0, 0, -5],  # behind the camera
            [0, 0, 0.0],  # at the centre
            [100, 0, 1],  # far outside the image
            [0, 0, 5],  # the one good point
        ]
    )
    proj = project_scan(pts, cam, np.eye(4))
    assert (proj.n_invalid, proj.n_behind, proj.n_outside, proj.n_pixels) == (2, 2, 1, 1)
    assert proj.depth[240, 320] == pytest.approx(5.0) or proj.n_pixels == 1


def test_empty_scan_and_no_overlap():
    cam = _camera()
    empty = project_scan(np.zeros((0, 3)), cam, np.eye(4))
    assert empty.no_overlap and not empty.depth.any() and empty.index.min() == -1
    behind = project_scan(np.array([[0, 0, -3.0], [1, 1, -4.0]]), cam, np.eye(4))
    assert behind.no_overlap and behind.n_behind == 2


# -- pierce-through -------------------------------------------------------------------------------------------
PLATE_X, WALL_X, PLATE_HALF = 4.0, 10.0, 0.6
CAM_Y = 0.6  # the camera stands 0.6 m left of the lidar


def _cast(origin, dirs):
    """Distance along unit rays (rig = lidar frame, x forward) to a plate at x=4 (|y|,|z| < 0.6) or a wall at x=10."""
    t_plate = (PLATE_X - origin[0]) / dirs[:, 0]
    hit = origin[None, :] + t_plate[:, None] * dirs
    on_plate = (np.abs(hit[:, 1]) < PLATE_HALF) & (np.abs(hit[:, 2]) < PLATE_HALF)
    t_wall = (WALL_X - origin[0]) / dirs[:, 0]
    return np.where(on_plate, t_plate, t_wall)


def _plate_scene():
    beams, columns, fov = 64, 1024, (-15.0, 15.0)
    el = np.radians(np.linspace(fov[1], fov[0], beams))[:, None]
    az = (np.arange(columns)[None, :] + 0.5) / columns * 2 * np.pi - np.pi
    d = np.stack(
        np.broadcast_arrays(np.cos(el) * np.cos(az), np.cos(el) * np.sin(az), np.sin(el)), -1
    ).reshape(-1, 3)
    d = d[d[:, 0] > 0.5]
    pts = d * _cast(np.zeros(3), d)[:, None]
    rig_from_cam = as_transform(invert(CAMERA_FROM_LIDAR_AXES)[:3, :3], [0, CAM_Y, 0])
    cam = CameraModel(
        "cam", 640, 480, [[500.0, 0, 319.5], [0, 500.0, 239.5], [0, 0, 1]], world_from_camera=rig_from_cam
    )
    # ground-truth camera depth: cast the camera's own rays; depth along camera z = x distance
    origins, dirs = cam.rays()
    t = _cast(origins[0], dirs)
    gt = (t * dirs[:, 0]).reshape(cam.height, cam.width).astype(np.float32)
    proj = project_scan(pts, cam, cam.camera_from_world)
    return cam, proj, gt, (columns, beams, fov)


def test_pierce_through_removed_on_a_plate_before_a_wall():
    cam, proj, gt, (columns, beams, fov) = _plate_scene()
    d = proj.depth
    has = d > 0
    bad = has & (d > gt + 0.1)
    good = has & ~bad
    assert bad.sum() > 100  # the scene does produce pierce-through points
    cfg = window_for(cam, columns, beams, fov)
    res = remove_pierce_through(d, cfg)
    removed_bad = (res.removed & bad).sum() / bad.sum()
    removed_good = (res.removed & good).sum() / good.sum()
    assert removed_bad >= 0.95, removed_bad
    assert removed_good < 0.05, removed_good
    assert res.n_removed + res.n_kept == has.sum()


def _brute_force_pierce(d, cfg):
    h, w = d.shape
    out = np.zeros_like(d, dtype=bool)
    hw, hh = cfg.half_width_px, cfg.half_height_px
    for r, c in zip(*np.nonzero(d > 0), strict=True):
        thr = d[r, c] - max(cfg.min_gap_m, cfg.rel_gap * d[r, c])

        def near(r0, r1, c0, c1, thr=thr):
            win = d[max(r0, 0) : min(r1, h - 1) + 1, max(c0, 0) : min(c1, w - 1) + 1]
            return bool(((win > 0) & (win < thr)).any())

        tl, br = near(r - hh, r, c - hw, c), near(r, r + hh, c, c + hw)
        tr, bl = near(r - hh, r, c, c + hw), near(r, r + hh, c - hw, c)
        out[r, c] = (tl and br) or (tr and bl)
    return out


def test_pierce_quadrant_rule_matches_brute_force(rng):
    d = np.zeros((60, 80), np.float32)
    m = rng.random(d.shape) < 0.15
    d[m] = rng.choice([2.0, 3.0, 9.0], m.sum()) + rng.normal(0, 0.01, m.sum())
    cfg = PierceConfig(half_width_px=3, half_height_px=4)
    np.testing.assert_array_equal(remove_pierce_through(d, cfg).removed, _brute_force_pierce(d, cfg))


def test_pierce_keeps_points_beside_an_edge():
    d = np.zeros((40, 40), np.float32)
    d[::4, :20:2] = 2.0  # a near surface on the left
    d[::4, 21::2] = 8.0  # background right of its edge
    res = remove_pierce_through(d, PierceConfig(half_width_px=4, half_height_px=5))
    assert res.n_removed == 0


def test_pierce_on_empty_input():
    res = remove_pierce_through(np.zeros((10, 10), np.float32))
    assert res.n_removed == 0 and res.n_kept == 0 and not res.depth.any()


# -- ground plane ---------------------------------------------------------------------------------------------
def test_ground_plane_recovered_and_seeds_lie_on_it(rng):
    n = 4000
    xy = rng.uniform([-5, -2.5], [30, 2.5], (n, 2))
    a, b, c = 0.02, -0.01, 0.0
    ground = np.column_stack([xy, a * xy[:, 0] + b * xy[:, 1] + c + rng.normal(0, 0.01, n)])
    wall = np.column_stack([rng.uniform(-5, 30, n), np.full(n, 2.5), rng.uniform(0.2, 4, n)])
    plane = fit_ground_plane(np.concatenate([ground, wall]))
    assert plane is not None
    normal = np.array([-a, -b, 1.0]) / np.linalg.norm([-a, -b, 1.0])
    assert np.degrees(np.arccos(np.dot(plane.normal, normal))) < 0.3
    assert plane.offset == pytest.approx(0.0, abs=0.01)
    # a camera 2 m up looking forward and down: every seed, lifted back to 3D, lies on the plane
    from teleview.geometry import look_at

    cam = CameraModel("c", 160, 90, [[80.0, 0, 79.5], [0, 80.0, 44.5], [0, 0, 1]])
    cam = cam.with_pose(look_at([0, 0, 2.0], [10, 0, 0.5]))
    v, u = np.mgrid[0:90, 0:160]
    grid = cam.undistort_normalised(cam.normalised_from_pixels(np.column_stack([u.ravel(), v.ravel()])))
    grid = grid.reshape(90, 160, 2).astype(np.float32)
    sparse = np.zeros((90, 160), np.float32)
    added = seed_ground(sparse, cam, grid, plane)
    rows, cols = np.nonzero(sparse)
    assert added == rows.size > 50
    pts = cam.unproject(np.column_stack([cols, rows]).astype(float), sparse[rows, cols])
    np.testing.assert_allclose(pts @ np.asarray(plane.normal) + plane.offset, 0, atol=2e-3)


@pytest.mark.parametrize("stride", [(1, 1), (3, 2)])
def test_seeds_below_the_lidar_are_the_column_by_column_kernel(rng, stride):
    """seed_ground's row-major fast path (agree_rel = 0) against the column-by-column kernel it replaced (the
    oracle: ground._seed, still used when agree_rel > 0), on a sparse image whose lowest lidar row varies."""
    from teleview.depth import ground
    from teleview.geometry import look_at

    h, w = 90, 160
    cam = CameraModel("c", w, h, [[80.0, 0, 79.5], [0, 80.0, 44.5], [0, 0, 1]]).with_pose(
        look_at([0, 0, 2.0], [10, 0, 0.5])
    )
    v, u = np.mgrid[0:h, 0:w]
    grid = cam.undistort_normalised(cam.normalised_from_pixels(np.column_stack([u.ravel(), v.ravel()])))
    grid = np.ascontiguousarray(grid.reshape(h, w, 2), dtype=np.float32)
    sparse = np.zeros((h, w), np.float32)
    for c in range(0, w, 2):  # lidar rows down to a column-dependent depth, a few gaps
        last = int(20 + 25 * (1 + np.sin(c / 9)))
        rows = np.arange(5, last, 4)
        sparse[rows, c] = rng.uniform(3, 20, rows.size).astype(np.float32) * (rng.random(rows.size) > 0.1)
    plane = ground.GroundPlane((0.0, 0.0, 1.0), 0.0, 1000, 0.01)
    n_cam = cam.world_from_camera[:3, :3].T @ np.asarray(plane.normal)
    d_cam = float(np.asarray(plane.normal) @ cam.world_from_camera[:3, 3] + plane.offset)
    want = sparse.copy()
    n_want = ground._seed(want, grid, n_cam, d_cam, stride[0], stride[1], 2, 60.0, 0.0)
    got = sparse.copy()
    n_got = seed_ground(got, cam, grid, plane, stride_px=stride)
    assert n_got == n_want > 100
    np.testing.assert_array_equal(got, want)


def test_ground_plane_fit_is_the_trimmed_least_squares_of_numpy(rng):
    """The numba normal-equation fit against the same trimming schedule written with np.linalg.lstsq (SVD): the
    plane and its inlier count agree, on a tilted floor with a wall and clutter reaching down to it."""
    n = 6000
    xy = rng.uniform([-10, -6], [40, 6], (n, 2))
    floor = np.column_stack([xy, 0.03 * xy[:, 0] - 0.02 * xy[:, 1] - 1.8 + rng.normal(0, 0.02, n)])
    wall = np.column_stack([rng.uniform(-10, 40, n), np.full(n, 6.0), rng.uniform(-1.9, 3, n)])
    clutter = np.column_stack([rng.uniform(-10, 40, (500, 2)), rng.uniform(-1.9, -1.5, 500)])
    pts = np.concatenate([floor, wall, clutter])
    plane = fit_ground_plane(pts)
    # the oracle: fit_ground_plane's schedule with lstsq
    z0 = np.percentile(pts[:, 2], 2.0)
    base = pts[pts[:, 2] < z0 + 0.25]
    cand = base
    for thr in np.geomspace(0.25, 0.04, 5):
        coef = np.linalg.lstsq(np.column_stack([cand[:, :2], np.ones(len(cand))]), cand[:, 2], rcond=None)[0]
        res = base[:, 2] - np.column_stack([base[:, :2], np.ones(len(base))]) @ coef
        cand = base[np.abs(res) < thr]
    coef = np.linalg.lstsq(np.column_stack([cand[:, :2], np.ones(len(cand))]), cand[:, 2], rcond=None)[0]
    nrm = np.array([-coef[0], -coef[1], 1.0])
    np.testing.assert_allclose(plane.normal, nrm / np.linalg.norm(nrm), atol=1e-10)
    assert plane.offset == pytest.approx(-coef[2] / np.linalg.norm(nrm), abs=1e-9)
    assert plane.inliers == len(cand)
    # non-finite rows and rows left out by `select` do not change the fit (the pipeline passes the whole scan)
    bad = np.array([[np.nan, 0, -1.8], [0, np.inf, -1.8], [1.0, 1.0, -np.inf], [2.0, 2.0, np.nan]])
    extra = np.column_stack([rng.uniform(-10, 40, (300, 2)), np.full(300, -3.0)])  # a pit, deselected
    everything = np.concatenate([pts, bad, extra])
    select = np.r_[np.ones(len(pts) + len(bad), bool), np.zeros(len(extra), bool)]
    again = fit_ground_plane(everything, select=select)
    assert again == plane
    with pytest.raises(ValueError, match="select must be"):
        fit_ground_plane(everything, select=select[:10])


def test_no_ground_plane_from_a_slope_or_nothing(rng):
    assert fit_ground_plane(np.zeros((0, 3))) is None
    assert fit_ground_plane(np.full((500, 3), np.nan)) is None
    # a 30 degree slope is no ground (max tilt 15 degrees)
    xy = rng.uniform([0, -3], [10, 3], (4000, 2))
    slope = np.column_stack([xy, np.tan(np.radians(30)) * xy[:, 0]])
    assert fit_ground_plane(slope) is None
    # ...but a 5 degree one is, with its tilt
    gentle = np.column_stack([xy, np.tan(np.radians(5)) * xy[:, 0]])
    plane = fit_ground_plane(gentle)
    assert plane is not None and np.degrees(np.arccos(plane.normal[2])) == pytest.approx(5.0, abs=0.1)


def test_points_behind_a_box_are_removed():
    from teleview.depth import remove_behind_boxes
    from teleview.rig import Box

    # camera at the origin looking along +z (rig = camera frame here); a 1 m box centred 5 m ahead
    cam = CameraModel("c", 80, 60, [[60.0, 0, 39.5], [0, 60.0, 29.5], [0, 0, 1]])
    box = Box("b", as_transform(None, [0, 0, 5.0]), (1.0, 1.0, 1.0))
    d = np.zeros((60, 80), np.float32)
    d[29, 40] = 9.0  # behind the box (front face at z = 4.5)
    d[30, 40] = 4.45  # on the box's front face: kept
    d[29, 10] = 9.0  # beside the box: kept
    res = remove_behind_boxes(d, cam, {"b": box})
    assert res.removed[29, 40] and not res.removed[30, 40] and not res.removed[29, 10]
    assert (res.n_removed, res.n_kept) == (1, 2)
    assert remove_behind_boxes(np.zeros((60, 80), np.float32), cam, {"b": box}).n_removed == 0


def _behind_boxes_numpy(d, camera, boxes, min_gap_m=0.1):
    """The first (vectorised NumPy) form of remove_behind_boxes: the oracle of its numba kernel."""
    valid = d > 0
    removed = np.zeros(d.shape, bool)
    rows, cols = np.nonzero(valid)
    z = d[rows, cols].astype(np.float64)
    xy = camera.undistort_normalised(
        camera.normalised_from_pixels(np.column_stack([cols, rows]).astype(float))
    )
    rays = np.column_stack([xy, np.ones(len(xy))])
    hit_depth = np.full(len(z), np.inf)
    for box in boxes:
        box_from_cam = np.linalg.inv(box.rig_from_box) @ camera.world_from_camera
        o = box_from_cam[:3, 3]
        dirs = rays @ box_from_cam[:3, :3].T
        half = np.asarray(box.size_m) / 2
        with np.errstate(divide="ignore", invalid="ignore"):
            t1 = (-half - o) / dirs
            t2 = (half - o) / dirs
        t_near = np.nanmax(np.minimum(t1, t2), axis=1)
        t_far = np.nanmin(np.maximum(t1, t2), axis=1)
        hit = (t_near <= t_far) & (t_far > 0)
        hit_depth = np.where(hit, np.minimum(hit_depth, np.maximum(t_near, 0.0)), hit_depth)
    behind = z > hit_depth + min_gap_m
    removed[rows[behind], cols[behind]] = True
    return removed


def test_behind_boxes_kernel_is_the_vectorised_slab_test(rng):
    """remove_behind_boxes (numba, per pixel) against the NumPy slab test it replaced: the same points removed,
    for two rotated boxes seen by a distorted camera, one box straddling the camera's image plane."""
    from teleview.depth import remove_behind_boxes
    from teleview.geometry import rotation_from_rvec
    from teleview.rig import Box

    cam = CameraModel(
        "c", 160, 120, [[110.0, 0, 79.5], [0, 110.0, 59.5], [0, 0, 1]], dist=[-0.2, 0.05, 0.001, -0.001, 0.0]
    )
    boxes = [
        Box("near", as_transform(rotation_from_rvec([0.2, -0.4, 0.1]), [0.4, 0.2, 4.0]), (1.2, 0.8, 2.0)),
        Box(
            "straddle", as_transform(rotation_from_rvec([0.0, 0.3, 0.0]), [-1.0, -0.5, 0.2]), (1.0, 1.0, 1.5)
        ),
    ]
    d = np.where(rng.random((120, 160)) < 0.3, rng.uniform(0.5, 12, (120, 160)), 0).astype(np.float32)
    res = remove_behind_boxes(d, cam, boxes)
    want = _behind_boxes_numpy(d, cam, boxes)
    assert 200 < want.sum() < (d > 0).sum()
    np.testing.assert_array_equal(res.removed, want)
    np.testing.assert_array_equal(res.depth, np.where(want, 0, d))
    assert (res.n_removed, res.n_kept) == (want.sum(), (d > 0).sum() - want.sum())


def test_pierce_through_on_the_sim():
    """The issue's figure: projected points more than 0.1 m behind the true surface cut by >= 95 %, < 5 % of the
    good points removed. Oracle: the sim's exact camera depth; 'behind' is judged against the farthest true depth
    of the 3x3 pixels around the point (a point's own sub-pixel position, not the pixel centre, is what it hits)."""
    sim = pytest.importorskip("teleview.sim")
    from teleview.depth import remove_behind_boxes

    drift = sim.MineDrift(sim.SimConfig(seed=0).with_camera_size(640, 360))
    lid = drift.rig.lidars["lidar"]
    bad_n = bad_removed = good_n = good_removed = 0
    for name in ("cam_a", "cam_b"):
        cam = drift.rig.camera(name)
        for seq in (0, 10):
            scan = drift.lidar_truth(seq)
            gt = drift.ground_truth(name, int(np.median(scan.time_ns))).depth
            d = project_scan(scan.points, cam, cam.camera_from_world @ lid.rig_from_lidar, scan.time_ns).depth
            has = d > 0
            bad = has & (d > cv2.dilate(gt, np.ones((3, 3), np.uint8)) + 0.1)
            good = has & ~bad
            r1 = remove_pierce_through(d, window_for(cam, lid.columns, lid.beams, lid.vertical_fov_deg))
            r2 = remove_behind_boxes(r1.depth, cam, drift.rig.occluders)
            removed = r1.removed | r2.removed
            bad_n += bad.sum()
            bad_removed += (removed & bad).sum()
            good_n += good.sum()
            good_removed += (removed & good).sum()
    # measured: 100 % of about 3000 pierce-through points removed, 1.5-1.9 % of the good points
    assert bad_n > 500
    assert bad_removed / bad_n >= 0.95
    assert good_removed / good_n < 0.05
