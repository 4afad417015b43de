"""Bundle adjustment of feature tracks (scene points of unknown position) that can hold a rig structure: the
refinement after targetless (SfM) mapping.

Each view ``v`` is one image of physical camera ``camera[v]`` at rig position ``position[v]``. With ``rig=True``
its pose is the chain

    camera_from_world[v] = camera_from_rig[camera[v]] @ rig_from_world[position[v]]

with ``camera_from_rig[0] = I`` and intrinsics shared by all views of a physical camera (the thesis's dolly: the
same relative pose down a column, the same intrinsics along a row). With ``rig=False`` every view has its own
intrinsics and pose (what SfM treats the 15 dolly views as). The gauge: the first position's (or view's) pose is
held; the scale is held by a known distance between two camera centres. Levenberg-Marquardt (Huber loss, the
points eliminated by Schur complement) with a sparse Jacobian by grouped finite differences. Transforms 4x4 float64 metres; pixels in the
project's convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleview.geometry import CameraModel, invert

from .bundle import _pose_vec, average_transforms, rodrigues_batch
from .least_squares import LMSettings, levenberg_marquardt, sparse_jacobian
from .models import camera_from_params, n_params, params_from_camera, project_camera_frame

__all__ = ["Tracks", "TrackBundleResult", "bundle_adjust_tracks"]


@dataclass(frozen=True)
class Tracks:
    """Observations of scene points: observation ``i`` is point ``point[i]`` seen in view ``view[i]`` at
    ``pixels[i]`` ((M, 2), project pixel convention)."""

    view: np.ndarray
    point: np.ndarray
    pixels: np.ndarray

    def __post_init__(self) -> None:
        m = len(self.view)
        if len(self.point) != m or np.shape(self.pixels) != (m, 2):
            raise ValueError(
                f"tracks: view ({len(self.view)}), point ({len(self.point)}) and pixels {np.shape(self.pixels)} "
                "must describe the same (M) observations, pixels as (M, 2)"
            )


@dataclass
class TrackBundleResult:
    """Refined per-view cameras (``world_from_camera`` in metres), the refined points (N, 3), the RMS
    reprojection error of the inlying observations (px) and the number of observations used."""

    cameras: list[CameraModel]
    points_in_world: np.ndarray
    rms_px: float
    observations: int


def _rig_start(cameras, cam_of_view, pos_of_view, n_cams, n_pos):
    """camera_from_rig per camera and rig_from_world per position from per-view poses (chordal means)."""
    cfw = {
        (int(c), int(p)): cameras[v].camera_from_world
        for v, (c, p) in enumerate(zip(cam_of_view, pos_of_view, strict=True))
    }
    mounts = [np.eye(4)]
    for c in range(1, n_cams):
        cand = [cfw[(c, p)] @ invert(cfw[(0, p)]) for p in range(n_pos) if (c, p) in cfw and (0, p) in cfw]
        if not cand:
            raise ValueError(f"rig bundle: camera {c} never seen at a position where camera 0 is registered")
        mounts.append(average_transforms(cand))
    stations = []
    for p in range(n_pos):
        cand = [invert(mounts[c]) @ cfw[(c, p)] for c in range(n_cams) if (c, p) in cfw]
        if not cand:
            raise ValueError(f"rig bundle: no registered view at rig position {p}")
        stations.append(average_transforms(cand))
    return mounts, stations


def bundle_adjust_tracks(
    tracks: Tracks,
    camera_of_view: np.ndarray,
    position_of_view: np.ndarray,
    start_cameras: list[CameraModel],
    start_points_in_world: np.ndarray,
    rig: bool = True,
    known_distance: tuple[int, int, float] | None = None,
    model: str = "pinhole4",
    loss_scale_px: float = 1.0,
    max_points: int = 4000,
    min_track_length: int = 3,
) -> TrackBundleResult:
    """Refine intrinsics, poses and points from feature tracks; ``rig`` holds the rig structure (module doc).

    ``known_distance`` = (view a, view b, metres) between two camera centres fixes the scale (by default the
    start's distance between the first and the last view is kept). Only the ``max_points`` points with the
    longest tracks (at least ``min_track_length`` views) are used: thousands are plenty for a few cameras.
    Observations beyond ``loss_scale_px`` count linearly (Huber)."""
    cam_of_view = np.asarray(camera_of_view, dtype=np.int64)
    pos_of_view = np.asarray(position_of_view, dtype=np.int64)
    n_views = len(start_cameras)
    if len(cam_of_view) != n_views or len(pos_of_view) != n_views:
        raise ValueError(
            f"{n_views} start cameras but {len(cam_of_view)} camera and {len(pos_of_view)} position indices"
        )
    pts0 = np.asarray(start_points_in_world, dtype=np.float64)
    # the points with the longest tracks
    length = np.bincount(tracks.point, minlength=len(pts0))
    order = np.argsort(-length, kind="stable")
    chosen = order[:max_points][length[order[:max_points]] >= min_track_length]
    if len(chosen) < 20:
        raise ValueError(f"rig bundle: only {len(chosen)} points seen in {min_track_length} or more views")
    remap = np.full(len(pts0), -1)
    remap[chosen] = np.arange(len(chosen))
    keep = remap[tracks.point] >= 0
    obs_view, obs_point, obs_px = tracks.view[keep], remap[tracks.point[keep]], tracks.pixels[keep]
    n_pts = len(chosen)

    n_intr = n_params(model)
    if rig:
        n_cams, n_pos = int(cam_of_view.max()) + 1, int(pos_of_view.max()) + 1
        group, mount, station = cam_of_view, cam_of_view, pos_of_view
        mounts, stations = _rig_start(start_cameras, cam_of_view, pos_of_view, n_cams, n_pos)
        intr0 = np.array(
            [
                np.median(
                    [params_from_camera(start_cameras[v], model) for v in np.flatnonzero(cam_of_view == c)], 0
                )
                for c in range(n_cams)
            ]
        )
    else:
        n_cams = n_pos = n_views
        group = mount = np.arange(n_views)
        station = np.zeros(n_views, dtype=np.int64)
        mounts = [c.camera_from_world for c in start_cameras]
        stations = [np.eye(4)]
        intr0 = np.array([params_from_camera(c, model) for c in start_cameras])
    # parameters: intrinsics per group | mounts 1.. (rig) or every view but the first (free) | stations 1.. | points
    # mount 0 and station 0 are held (the gauge)
    n_g, n_m, n_s = len(intr0), len(mounts), len(stations)
    o_m = n_g * n_intr
    o_s = o_m + 6 * (n_m - 1)
    o_p = o_s + 6 * (n_s - 1)
    size = o_p + 3 * n_pts
    x0 = np.concatenate(
        [intr0.ravel()]
        + [_pose_vec(t) for t in mounts[1:]]
        + [_pose_vec(t) for t in stations[1:]]
        + [pts0[chosen].ravel()]
    )
    m0_vec, s0_vec = _pose_vec(mounts[0]), _pose_vec(stations[0])
    if known_distance is None:
        a, b = 0, n_views - 1
        dist_m = float(np.linalg.norm(start_cameras[a].centre_in_world - start_cameras[b].centre_in_world))
    else:
        a, b, dist_m = known_distance
    weight_per_m = 1e4  # 0.1 mm of scale error costs as much as a pixel: the scale is a gauge, held firmly

    def view_poses(x):
        mv = np.vstack([m0_vec, x[o_m:o_s].reshape(-1, 6)])
        sv = np.vstack([s0_vec, x[o_s:o_p].reshape(-1, 6)])
        rm, rs = rodrigues_batch(mv[:, :3]), rodrigues_batch(sv[:, :3])
        r = rm[mount] @ rs[station]
        t = np.einsum("vij,vj->vi", rm[mount], sv[station, 3:]) + mv[mount, 3:]
        return r, t

    def reprojection(x):
        r, t = view_poses(x)
        pts = x[o_p:].reshape(-1, 3)
        pc = np.einsum("nij,nj->ni", r[obs_view], pts[obs_point]) + t[obs_view]
        intr = x[:o_m].reshape(n_g, n_intr)
        res = project_camera_frame(pc, intr[group[obs_view]], model) - obs_px
        return np.nan_to_num(res, nan=1e3).ravel()

    def distance(x):
        r, t = view_poses(x)
        ca, cb = -r[a].T @ t[a], -r[b].T @ t[b]  # camera centres
        return weight_per_m * (np.linalg.norm(ca - cb) - dist_m)

    # Jacobian structure: each observation's two rows touch its group's intrinsics, mount, station and point
    rows, cols = [], []
    obs = np.arange(len(obs_view))
    blocks = [(group[obs_view] * n_intr, n_intr, np.ones(len(obs), bool))]
    blocks.append((o_m + 6 * (mount[obs_view] - 1), 6, mount[obs_view] > 0))
    blocks.append((o_s + 6 * (station[obs_view] - 1), 6, station[obs_view] > 0))
    blocks.append((o_p + 3 * obs_point, 3, np.ones(len(obs), bool)))
    for base, width, sel in blocks:
        for k in range(width):
            for comp in (0, 1):
                rows.append(2 * obs[sel] + comp)
                cols.append(base[sel] + k)
    rows, cols = np.concatenate(rows), np.concatenate(cols)
    # colours: parameters of one colour never touch the same observation (bundle.py's coloured differences)
    colours = np.concatenate(
        [
            np.tile(np.arange(n_intr), n_g),
            n_intr + np.tile(np.arange(6), n_m - 1),
            n_intr + 6 + np.tile(np.arange(6), n_s - 1),
            n_intr + 12 + np.tile(np.arange(3), n_pts),
        ]
    )
    x = _solve(reprojection, distance, x0, rows, cols, colours, size, o_p, loss_scale_px)
    r, t = view_poses(x)
    intr = x[:o_m].reshape(n_g, n_intr)
    cams = []
    for v in range(n_views):
        cfw = np.eye(4)
        cfw[:3, :3], cfw[:3, 3] = r[v], t[v]
        c0 = start_cameras[v]
        cams.append(camera_from_params(intr[group[v]], model, c0.size, c0.name, invert(cfw)))
    res = reprojection(x).reshape(-1, 2)
    inl = np.linalg.norm(res, axis=1) < 3 * loss_scale_px
    return TrackBundleResult(
        cams, x[o_p:].reshape(-1, 3), float(np.sqrt(np.mean(np.sum(res[inl] ** 2, axis=1)))), int(len(obs))
    )


def _solve(reprojection, distance, x, rows, cols, colours, size, n_cam, loss_scale_px):
    """Levenberg-Marquardt with Huber IRLS weights; each step eliminates the points (their 3x3 blocks) and solves
    the reduced camera system (Schur complement). The scale row's derivatives by plain differences. Parameters
    before ``n_cam`` are the cameras' (intrinsics, then poses), the rest the points'."""
    from scipy.sparse import csr_matrix, diags

    def weights(r):
        norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
        return np.repeat(np.minimum(1.0, loss_scale_px / np.maximum(norm, 1e-12)), 2)

    def evaluate(x):
        r, d = reprojection(x), distance(x)
        norm = np.linalg.norm(r.reshape(-1, 2), axis=1)
        c = np.minimum(norm, loss_scale_px)
        return float(np.sum(c * c + 2 * loss_scale_px * np.maximum(norm - loss_scale_px, 0)) + d * d), (r, d)

    def distance_gradient(x):
        g = np.zeros(size)
        for c in range(n_cam):
            e = np.zeros(size)
            e[c] = 1e-7
            g[c] = (distance(x + e) - distance(x - e)) / 2e-7
        return g

    n_pts = (size - n_cam) // 3
    base = n_cam + 3 * np.arange(n_pts)
    # row / column indices (within the point block) of every point's 3x3 block
    vr = (np.repeat(base, 9) + np.tile(np.repeat(np.arange(3), 3), n_pts)) - n_cam
    vc = (np.repeat(base, 9) + np.tile(np.tile(np.arange(3), 3), n_pts)) - n_cam

    def linearise(x, rd):
        r, d = rd
        jac = sparse_jacobian(reprojection, x, rows, cols, colours, size)
        w = weights(r)
        gd = distance_gradient(x)
        gd_sparse = csr_matrix(gd[None, :])
        a = (jac.T @ diags(w) @ jac + gd_sparse.T @ gd_sparse).tocsr()
        g = jac.T @ (w * r) + gd * d
        v = np.asarray(a[n_cam:, n_cam:][vr, vc]).reshape(-1, 3, 3)
        return a[:n_cam, :n_cam].toarray(), a[:n_cam, n_cam:].toarray(), v, g

    x, _, _ = levenberg_marquardt(
        x,
        evaluate,
        linearise,
        lambda system, lam: _schur_step(*system, n_cam, lam),
        LMSettings(max_iter=50, lam=1e-4, lam_max=1e8),
        converged=lambda cost, new_cost, step, new_x: cost - new_cost < 1e-6 * cost,
    )
    return x


def _schur_step(u, w, v, g, n_cam, lam):
    """Damped Gauss-Newton step for [[U, W], [W^T, V]] with V block-diagonal (3x3 per point): points eliminated."""
    ud = u + lam * np.diag(np.maximum(np.diag(u), 1e-12))
    idx = np.arange(3)
    vd = v.copy()
    vd[:, idx, idx] += lam * np.maximum(v[:, idx, idx], 1e-12)
    vinv = np.linalg.inv(vd)
    gc, gp = g[:n_cam], g[n_cam:].reshape(-1, 3)
    w3 = w.reshape(n_cam, -1, 3)
    wv = np.einsum("cnk,nkl->cnl", w3, vinv).reshape(n_cam, -1)
    s = ud - wv @ w.T
    dc = np.linalg.solve(s, -(gc - wv @ g[n_cam:]))
    dp = -np.einsum("nkl,nl->nk", vinv, gp + (w.T @ dc).reshape(-1, 3))
    return np.concatenate([dc, dp.ravel()])
