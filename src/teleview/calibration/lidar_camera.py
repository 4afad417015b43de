"""Camera-lidar extrinsics: from a board seen by both sensors, and a targetless refinement that aligns lidar depth
edges with image edges (for checking drift in the field).

Frames: lidar x forward, y left, z up; camera x right, y down, z forward; the result is ``camera_from_lidar`` (4x4,
metres). Pixels follow the project convention.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.optimize import least_squares

from teleview.geometry import (
    CameraModel,
    as_transform,
    invert,
    rotation_from_rvec,
    rvec_from_rotation,
    transform_points,
)

from .least_squares import LMSettings, damped_step, levenberg_marquardt

__all__ = [
    "fit_plane_ransac",
    "board_plane_in_camera",
    "calibrate_lidar_from_planes",
    "scan_rings",
    "lidar_depth_edges",
    "image_edge_field",
    "image_edge_points",
    "image_edge_distance",
    "image_edge_distances",
    "DEFAULT_EDGE_FRACTIONS",
    "EdgeFrame",
    "edge_alignment_score",
    "refine_lidar_by_edges",
    "profile_edge_offset",
    "refine_lidar_with_restarts",
    "pose_difference",
    "pose_errors_by_axis",
    "equal_axis_perturbations",
]


def pose_difference(a_from_b: np.ndarray, reference: np.ndarray) -> tuple[float, float]:
    """(translation difference in metres, rotation difference in degrees) between two transforms."""
    d = a_from_b @ invert(reference)
    return float(np.linalg.norm(a_from_b[:3, 3] - reference[:3, 3])), float(
        np.degrees(np.linalg.norm(rvec_from_rotation(d[:3, :3])))
    )


def _perturb(transform: np.ndarray, x: np.ndarray) -> np.ndarray:
    """Left-multiply ``transform`` by the small motion x = (rotation vector rad, translation m)."""
    return as_transform(rotation_from_rvec(x[:3]), x[3:]) @ transform


# -- with a board ---------------------------------------------------------------------------------------------------
def fit_plane_ransac(points: np.ndarray, threshold_m: float = 0.02, iterations: int = 500, seed: int = 0):
    """Dominant plane of (N, 3) points: (unit normal, offset d with n.x = d, inlier mask); least-squares refit on
    the inliers."""
    p = np.asarray(points, dtype=np.float64)
    if len(p) < 3:
        raise ValueError(f"plane fit needs at least 3 points, got {len(p)}")
    rng = np.random.default_rng(seed)
    best = None
    for _ in range(iterations):
        a, b, c = p[rng.choice(len(p), 3, replace=False)]
        n = np.cross(b - a, c - a)
        norm = np.linalg.norm(n)
        if norm < 1e-12:
            continue
        n /= norm
        inl = np.abs(p @ n - n @ a) < threshold_m
        if best is None or inl.sum() > best.sum():
            best = inl
    if best is None:
        raise ValueError("plane fit: all samples were degenerate (collinear points)")
    q = p[best]
    centroid = q.mean(axis=0)
    _, _, vt = np.linalg.svd(q - centroid)
    n = vt[-1]
    inl = np.abs((p - centroid) @ n) < threshold_m
    return n, float(n @ centroid), inl


def board_plane_in_camera(camera_from_board: np.ndarray) -> tuple[np.ndarray, float]:
    """The board plane in the camera frame as (unit normal, d) with n.x = d (the board's z axis is its normal)."""
    n = camera_from_board[:3, 2]
    return n, float(n @ camera_from_board[:3, 3])


def calibrate_lidar_from_planes(
    camera_from_board: list[np.ndarray],
    board_points_in_lidar: list[np.ndarray],
    initial: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray]:
    """``camera_from_lidar`` that puts each view's lidar board points onto the board plane the camera sees
    (point-to-plane least squares). Needs three or more board orientations that are not parallel. Returns
    (camera_from_lidar, residuals in metres)."""
    if len(camera_from_board) != len(board_points_in_lidar):
        raise ValueError(
            f"{len(camera_from_board)} board poses but {len(board_points_in_lidar)} lidar point sets"
        )
    planes = [board_plane_in_camera(t) for t in camera_from_board]
    normals = np.array([n for n, _ in planes])
    if len(planes) < 3 or np.linalg.svd(normals, compute_uv=False)[-1] < 0.05:
        raise ValueError("camera-lidar from planes needs at least 3 board orientations whose normals span 3D")
    start = np.eye(4) if initial is None else np.asarray(initial, dtype=np.float64)
    if initial is None:
        # a start from plane correspondences: rotation from normals (Kabsch), translation from offsets
        lid = [fit_plane_ransac(p)[:2] for p in board_points_in_lidar]
        nl = np.array([n for n, _ in lid])
        # orient lidar normals so their offsets have the camera offsets' sign (both planes face their sensor)
        flip = np.array(
            [
                np.sign(d_l) * np.sign(d_c) if abs(d_l) > 1e-9 else 1.0
                for (_, d_l), (_, d_c) in zip(lid, planes, strict=True)
            ]
        )
        nl = nl * flip[:, None]
        dl = np.array([d for _, d in lid]) * flip
        u, _, vt = np.linalg.svd(normals.T @ nl)
        r = u @ np.diag([1, 1, np.linalg.det(u @ vt)]) @ vt
        dc = np.array([d for _, d in planes])
        t, *_ = np.linalg.lstsq(normals, dc - dl, rcond=None)
        start = as_transform(r, t)
    pts = [np.asarray(p, dtype=np.float64) for p in board_points_in_lidar]

    def fun(x):
        t = _perturb(start, x)
        return np.concatenate([transform_points(t, p) @ n - d for p, (n, d) in zip(pts, planes, strict=True)])

    sol = least_squares(fun, np.zeros(6), method="lm", xtol=1e-14, ftol=1e-14)
    return _perturb(start, sol.x), fun(sol.x)


# -- targetless: depth edges against image edges ---------------------------------------------------------------------
def scan_rings(points_in_lidar: np.ndarray, cut_azimuth_rad: float = 0.0) -> np.ndarray:
    """Ring index (N,) int64 from 1 of each point of a spinning lidar scan stored ring after ring, each ring one
    sweep cut at ``cut_azimuth_rad`` (KITTI's Velodyne order: rings from the top laser down, cut straight ahead,
    where the cameras are triggered; a ring's first returns may lie well past the cut where the beam saw nothing).

    A new ring starts where the sweep passes the cut azimuth; the sweep's sense (clockwise or not) is the sign of
    the median step between points. Consecutive points of one ring are azimuth neighbours; the last point of a
    ring and the first of the next are not, though their azimuths may differ by less than one step."""
    p = np.asarray(points_in_lidar, dtype=np.float64)
    if len(p) < 2:
        return np.ones(len(p), dtype=np.int64)
    az = np.arctan2(p[:, 1], p[:, 0])
    step = np.angle(np.exp(1j * np.diff(az)))
    sense = 1.0 if np.median(step) >= 0 else -1.0
    swept = np.mod(sense * (az - cut_azimuth_rad), 2 * np.pi)  # azimuth swept since the cut
    return np.cumsum(np.concatenate([[True], np.diff(swept) < -np.pi])).astype(np.int64)


def lidar_depth_edges(
    points_in_lidar: np.ndarray,
    min_jump_m: float = 0.5,
    min_range_m: float = 2.0,
    near_m: float = 8.0,
    edge_offset: float = 0.0,
):
    """Depth-discontinuity points of a spinning lidar scan (Levinson and Thrun's edge measure).

    The scan is split into rings (:func:`scan_rings`); along each ring a point whose range is ``min_jump_m``
    shorter than a neighbour's is the near side of an edge. The object's true edge lies somewhere in the gap
    between that point's ray and the far neighbour's: ``edge_offset`` places the edge point that fraction of the
    way across the gap, at the near point's range. 0 keeps the near point (Levinson and Thrun); 0.5 is unbiased
    for a thin beam; a beam of angular half-width b widens near silhouettes by b, so that 0.5 - b / step is
    unbiased (a negative offset moves the point into the object). Returns (points (M, 3), weights (M,) = sqrt of
    the jump in metres, scaled down by ``near_m / range`` beyond ``near_m``: near edges are the ones that tell
    translation from rotation, so they count more)."""
    p = np.asarray(points_in_lidar, dtype=np.float64)[:, :3]
    rng_m = np.linalg.norm(p[:, :2], axis=1)
    ring = scan_rings(p)
    prev_r = np.concatenate([[np.inf], rng_m[:-1]])
    next_r = np.concatenate([rng_m[1:], [np.inf]])
    same_prev = np.concatenate([[False], ring[1:] == ring[:-1]])
    same_next = np.concatenate([ring[:-1] == ring[1:], [False]])
    jump_prev = np.where(same_prev, prev_r - rng_m, 0)
    jump_next = np.where(same_next, next_r - rng_m, 0)
    jump = np.maximum(jump_prev, jump_next)
    idx = np.nonzero((jump > min_jump_m) & (rng_m > min_range_m))[0]
    weights = np.sqrt(jump[idx]) * np.minimum(1.0, near_m / rng_m[idx])
    near = p[idx]
    if edge_offset != 0.0:
        far = p[np.where(jump_prev[idx] > jump_next[idx], idx - 1, idx + 1)]
        far_ray_at_near_range = far * (np.linalg.norm(near, axis=1) / np.linalg.norm(far, axis=1))[:, None]
        near = near + edge_offset * (far_ray_at_near_range - near)
    return near, weights


def image_edge_field(image: np.ndarray, sigma_px: float = 3.0, edge_fraction: float = 0.06) -> np.ndarray:
    """A smooth map of edge closeness, (H, W) float32 in [0, 1]: exp(-distance to the nearest strong edge / sigma).

    Strong edges are Canny edges whose gradient is in the top ``edge_fraction`` of the image's pixels, so that
    texture does not fill the map."""
    return np.exp(-image_edge_distance(image, edge_fraction) / sigma_px).astype(np.float32)


@dataclass
class EdgeFrame:
    """One camera image and its lidar scan for the targetless refinement: the camera (pose ignored), the image
    (H, W[, 3]) uint8 and the scan's points (N, 3+) in the lidar frame."""

    camera: CameraModel
    image: np.ndarray
    points_in_lidar: np.ndarray

    def __post_init__(self) -> None:
        shape = np.shape(self.image)
        if len(shape) < 2 or tuple(shape[:2]) != (self.camera.height, self.camera.width):
            got = f"{shape[1]}x{shape[0]}" if len(shape) >= 2 else f"shape {shape}"
            raise ValueError(
                f"image is {got} but camera {self.camera.name!r} is {self.camera.width}x{self.camera.height}: "
                "the image must come from the camera whose calibration is given"
            )


def _bilinear(field: np.ndarray, uv: np.ndarray) -> np.ndarray:
    h, w = field.shape
    u = np.clip(uv[:, 0], 0, w - 1.001)
    v = np.clip(uv[:, 1], 0, h - 1.001)
    u0, v0 = np.floor(u).astype(np.int64), np.floor(v).astype(np.int64)
    fu, fv = u - u0, v - v0
    return (
        field[v0, u0] * (1 - fu) * (1 - fv)
        + field[v0, u0 + 1] * fu * (1 - fv)
        + field[v0 + 1, u0] * (1 - fu) * fv
        + field[v0 + 1, u0 + 1] * fu * fv
    )


def edge_alignment_score(camera_from_lidar: np.ndarray, frames, fields, edges) -> float:
    """Weighted mean edge closeness of the projected lidar edge points (higher is better aligned)."""
    total, weight = 0.0, 0.0
    for fr, field, (pts, w) in zip(frames, fields, edges, strict=True):
        pc = transform_points(camera_from_lidar, pts)
        front = pc[:, 2] > 1.0
        px, _ = fr.camera.project_camera_points(pc[front])
        inside = fr.camera.in_image(px, 1.0)
        total += float(np.sum(w[front][inside] * _bilinear(field, px[inside])))
        weight += float(np.sum(w[front]))
    return total / max(weight, 1e-12)


def image_edge_points(image: np.ndarray, edge_fraction: float = 0.06, with_normals: bool = False):
    """Strong image edges at sub-pixel positions: ((M, 2) pixels (u, v), image (H, W)[, (M, 2) unit gradient
    directions if ``with_normals``]).

    Strong edges are Canny edges whose gradient is in the top ``edge_fraction`` of the image's pixels (as in
    :func:`image_edge_field`). Each edge pixel moves along its gradient direction to the peak of the parabola
    through the gradient magnitude at -1, 0 and +1 px (Devernay's sub-pixel Canny); pixels whose peak lies more
    than half a pixel away are beside the ridge and dropped."""
    import cv2

    g = np.asarray(image)
    if g.ndim == 3:
        g = cv2.cvtColor(g, cv2.COLOR_RGB2GRAY)
    g = cv2.GaussianBlur(g, (0, 0), 1.0)
    gx = cv2.Sobel(g, cv2.CV_32F, 1, 0, ksize=3)
    gy = cv2.Sobel(g, cv2.CV_32F, 0, 1, ksize=3)
    mag = np.hypot(gx, gy)
    hi = float(np.quantile(mag, 1 - edge_fraction))
    v, u = np.nonzero(cv2.Canny(g, hi / 2, hi, L2gradient=True))
    n = np.column_stack([gx[v, u], gy[v, u]])
    n /= np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-9)

    def along(sign):
        # bilinear in numpy: cv2.remap refuses maps of 32767 or more rows, and large images have more edge pixels
        return _bilinear(mag, np.column_stack([u + sign * n[:, 0], v + sign * n[:, 1]]))

    before, here, after = along(-1.0), mag[v, u], along(1.0)
    curvature = before - 2.0 * here + after
    peaked = curvature < -1e-6
    shift = np.full(len(u), np.inf)
    shift[peaked] = 0.5 * (before[peaked] - after[peaked]) / curvature[peaked]
    # a pixel whose peak lies beyond half a pixel is beside the ridge (Canny keeps some of those on diagonals)
    on_ridge = np.abs(shift) <= 0.5
    u, v, n, shift = u[on_ridge], v[on_ridge], n[on_ridge], shift[on_ridge]
    points = np.column_stack([u + shift * n[:, 0], v + shift * n[:, 1]])
    return (points, g.shape, n) if with_normals else (points, g.shape)


def image_edge_distance(
    image: np.ndarray, edge_fraction: float = 0.06, max_px: float | None = None
) -> np.ndarray:
    """Distance in pixels from each pixel centre to the nearest sub-pixel strong edge point
    (:func:`image_edge_points`), (H, W) float32, exact (a k-d tree); the image diagonal where there is no edge.
    With ``max_px``, distances beyond it read ``max_px`` (a faster search, for users that cap them anyway)."""
    from scipy.spatial import cKDTree

    points, (h, w), normals = image_edge_points(image, edge_fraction, with_normals=True)
    if len(points) == 0:
        return np.full((h, w), np.hypot(h, w), dtype=np.float32)
    # each point stands for a pixel's length of edge: add samples along its tangent, a quarter pixel apart, so the
    # distance near the edge is to the edge line rather than to a row of points a pixel apart
    tangent = np.column_stack([-normals[:, 1], normals[:, 0]])
    points = np.concatenate([points + t * tangent for t in (-0.5, -0.25, 0.0, 0.25, 0.5)])
    uu, vv = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    bound = np.inf if max_px is None else float(max_px)
    # an unbalanced tree without shrunk node boxes: built as fast, and queried over the pixel grid about twice as
    # fast as the default tree (the nearest distance does not depend on the tree)
    d, _ = cKDTree(points, balanced_tree=False, compact_nodes=False).query(
        np.column_stack([uu.ravel(), vv.ravel()]), workers=-1, distance_upper_bound=bound
    )
    return np.minimum(d, bound).reshape(h, w).astype(np.float32)


# the strong-edge thresholds the refinement averages over: 5 to 10 %, a factor of two holding the 6 % used alone
# before. One threshold decides which clutter edges exist; on the KITTI frames a single threshold's optimum moved by
# a centimetre from one threshold to the next, and split in two. The average merges the two, though the result still
# moves by a few millimetres with the range chosen (docs/calibration.md, calib.json lidar.threshold_ranges)
DEFAULT_EDGE_FRACTIONS = (0.05, 0.06, 0.07, 0.08, 0.09, 0.10)


def image_edge_distances(
    image: np.ndarray, edge_fractions=DEFAULT_EDGE_FRACTIONS, max_px: float | None = None
) -> np.ndarray:
    """:func:`image_edge_distance` at each strong-edge fraction, stacked: (K, H, W) float32 pixels, K =
    len(edge_fractions) (a single float gives K = 1)."""
    fractions = np.atleast_1d(np.asarray(edge_fractions, dtype=np.float64))
    if fractions.size == 0 or np.any((fractions <= 0) | (fractions >= 1)):
        raise ValueError(f"edge fractions must lie in (0, 1), got {edge_fractions!r}")
    return np.stack([image_edge_distance(image, float(f), max_px) for f in fractions])


def _distance_at_scale(distance_px: np.ndarray, scale_px: float) -> np.ndarray:
    """The edge distance seen at one scale of the coarse-to-fine schedule: capped at 3 scales (edges farther away
    say nothing) and blurred by half a scale (a smooth, wide basin at coarse scales). Each map of a (K, H, W)
    stack on its own, into one (K, H, W) float32 array; an (H, W) map gives (H, W)."""
    import cv2

    f = np.minimum(distance_px, 3.0 * scale_px).astype(np.float32)
    if scale_px <= 1:
        return f
    out = np.empty_like(f)
    for src, dst in zip(f.reshape(-1, *f.shape[-2:]), out.reshape(-1, *f.shape[-2:]), strict=True):
        cv2.GaussianBlur(src, (0, 0), scale_px / 2, dst=dst)
    return out


def _sample_with_gradient(field: np.ndarray, u: np.ndarray, v: np.ndarray):
    """Bilinear value and its (d/du, d/dv) at pixel coordinates (u, v) (N,) inside the field: (N,) arrays for an
    (H, W) field, (K, N) for a (K, H, W) stack of fields (each map sampled at the same pixels)."""
    h, w = field.shape[-2:]
    u = np.clip(u, 0, w - 1.001)
    v = np.clip(v, 0, h - 1.001)
    u0, v0 = u.astype(np.int64), v.astype(np.int64)
    fu, fv = u - u0, v - v0
    # gathered from the flattened maps: (K, N) arrays in row order, each map's values contiguous
    flat = field.reshape(*field.shape[:-2], h * w)
    at = v0 * w + u0
    a, b = np.take(flat, at, axis=-1), np.take(flat, at + 1, axis=-1)
    c, d = np.take(flat, at + w, axis=-1), np.take(flat, at + w + 1, axis=-1)
    val = a * (1 - fu) * (1 - fv) + b * fu * (1 - fv) + c * (1 - fu) * fv + d * fu * fv
    return val, (b - a) * (1 - fv) + (d - c) * fv, (c - a) * (1 - fu) + (d - b) * fu


class _EdgeObjective:
    """Robust edge distance of projected lidar edge points, summed over frames, with its Gauss-Newton terms.

    Parameters: x = (rotation vector rad, translation m) left-multiplying the start transform. Each edge point costs
    ``w * mean_k log(1 + (d_k / s)^2)`` (Cauchy) for its distances d_k to the nearest image edge at scale s on each of
    the frame's K edge-distance maps (one per strong-edge fraction); points that leave the image or pass behind the
    camera cost as much as one at the cap (3 scales), so running away is never rewarded."""

    def __init__(self, frames, edges, distances, start):
        self.frames, self.edges, self.start = frames, edges, start
        # each frame's maps as a (K, H, W) stack; a single (H, W) map is K = 1
        self.distances = [np.asarray(d).reshape((-1, *np.shape(d)[-2:])) for d in distances]

    def set_scale(self, scale_px: float, cache: dict | None = None) -> None:
        """Use the maps at ``scale_px`` (:func:`_distance_at_scale`); ``cache`` (scale -> each frame's (K, H, W)
        maps) keeps them for the next objective on the same distance maps."""
        self.scale = scale_px
        fields = None if cache is None else cache.get(scale_px)
        if fields is None:
            fields = [_distance_at_scale(stack, scale_px) for stack in self.distances]
            if cache is not None:
                cache[scale_px] = fields
        self.fields = fields

    def terms(self, x: np.ndarray):
        """(cost, J^T W J (6, 6), J^T W r (6,)) with the IRLS weights of the Cauchy loss.

        All K maps of a frame are sampled at once, as (K, N) arrays; each map's sums and products are then formed
        from arrays of its own, as a loop over the maps forms them (the same numbers, to the last bit)."""
        t = _perturb(self.start, x)
        s2 = self.scale**2
        cost, jtj, jtr = 0.0, np.zeros((6, 6)), np.zeros(6)
        cap_cost = np.log1p(9.0)
        steps = np.eye(3) * 1e-3
        for fr, fields, (pts, w) in zip(self.frames, self.fields, self.edges, strict=True):
            pc = transform_points(t, pts)
            px, _ = fr.camera.project_camera_points(pc)
            ok = (pc[:, 2] > 1.0) & fr.camera.in_image(px, 1.0)
            cost += cap_cost * float(np.sum(w[~ok]))
            pc, px, wk = pc[ok], px[ok], w[ok] / len(fields)
            n = len(pc)
            # d pixel / d camera point by central differences (any lens model), all six shifted copies projected
            # in one call; the chain rule below takes d pc = d rot x pc + d t
            shifted, _ = fr.camera.project_camera_points(
                np.concatenate([pc + sign * steps[k] for k in range(3) for sign in (1.0, -1.0)])
            )
            d, du, dv = _sample_with_gradient(fields, px[:, 0], px[:, 1])  # (K, N) each
            dd = d * d / s2
            # the Jacobian (K, N, 6): d distance / d rotation = pc x g, d distance / d translation = g
            jac = np.empty((*d.shape, 6))
            for k in range(3):
                q = (shifted[2 * k * n : (2 * k + 1) * n] - shifted[(2 * k + 1) * n : (2 * k + 2) * n]) / 2e-3
                jac[..., 3 + k] = du * q[:, 0] + dv * q[:, 1]
            g0, g1, g2 = jac[..., 3], jac[..., 4], jac[..., 5]
            jac[..., 0] = pc[:, 1] * g2 - pc[:, 2] * g1  # the cross product as np.cross forms it
            jac[..., 1] = pc[:, 2] * g0 - pc[:, 0] * g2
            jac[..., 2] = pc[:, 0] * g1 - pc[:, 1] * g0
            irls = wk / (1.0 + dd)
            for k in range(len(fields)):
                cost += float(np.sum(wk * np.log1p(dd[k])))
                # BLAS may sum a view into a larger array in another order than an array of its own
                jk, dk = jac[k].copy(), d[k].copy()
                weighted = jk * irls[k][:, None]
                jtj += weighted.T @ jk
                jtr += weighted.T @ dk
        return cost, jtj, jtr


def _refine(objective, x, axes, bounds, iterations=30):
    """Minimise the objective over the given parameter axes (the others held), damped Gauss-Newton with IRLS
    weights; steps are clipped to ``bounds`` (per-axis limits on the correction)."""
    axes = list(axes)
    tolerance = np.array([1e-5] * 3 + [1e-4] * 3)[axes]  # rad, m

    def evaluate(x):
        cost, jtj, jtr = objective.terms(x)
        return cost, (jtj, jtr)

    def project(x, step):
        cand = x.copy()
        cand[axes] = np.clip(cand[axes] + step, -bounds[axes], bounds[axes])
        return cand

    x, cost, _ = levenberg_marquardt(
        x,
        evaluate,
        lambda x, terms: (terms[0][np.ix_(axes, axes)], terms[1][axes]),
        lambda ab, lam: damped_step(*ab, lam),
        LMSettings(max_iter=iterations, up=4.0, down=3.0, lam_min=1e-6, lam_max=np.inf, max_tries=8),
        project,
        lambda cost, new_cost, step, new_x: np.max(np.abs(step) / tolerance) < 1,
    )
    return x, cost


ROTATION, TRANSLATION, ALL = (0, 1, 2), (3, 4, 5), (0, 1, 2, 3, 4, 5)
# (edge-distance scale in px, parameters refined): rotation first on wide basins (a degree moves edges ~13 px on
# KITTI, 5 cm only a few), then translation, then all six on ever finer maps
DEFAULT_SCHEDULE = ((8.0, ROTATION), (4.0, ROTATION), (4.0, TRANSLATION), (2.0, ALL), (1.0, ALL))


def _distance_stacks(frames, edge_fraction, schedule) -> list[np.ndarray]:
    """Each frame's :func:`image_edge_distances`, capped at the largest distance the schedule's maps can see
    (:func:`_distance_at_scale` caps at 3 scales)."""
    cap = 3.0 * max(scale for scale, _ in schedule)
    return [image_edge_distances(f.image, edge_fraction, cap) for f in frames]


def refine_lidar_by_edges(
    frames: list[EdgeFrame],
    initial_camera_from_lidar: np.ndarray,
    schedule: tuple[tuple[float, tuple[int, ...]], ...] = DEFAULT_SCHEDULE,
    min_jump_m: float = 0.5,
    edge_fraction: float | tuple[float, ...] = DEFAULT_EDGE_FRACTIONS,
    edge_offset: float = 0.0,
    max_rotation_deg: float = 3.0,
    max_translation_m: float = 0.2,
    distances: list[np.ndarray] | None = None,
) -> tuple[np.ndarray, dict]:
    """Refine ``camera_from_lidar`` by aligning lidar depth edges with image edges (after Levinson and Thrun, RSS
    2013), all frames in one joint objective.

    The cost is the Cauchy-robust distance of every projected lidar edge point to the nearest strong image edge,
    weighted as :func:`lidar_depth_edges` weighs the points and averaged over the strong-edge thresholds
    ``edge_fraction`` (one or several fractions of the image's gradients; :data:`DEFAULT_EDGE_FRACTIONS`). It is
    minimised coarse to fine over the stages of ``schedule``, each (scale of the edge-distance map in px,
    parameters refined): by default the rotation alone on 8 then 4 px maps, the translation alone on 4 px, then
    everything on 2 and 1 px, each stage by damped Gauss-Newton with analytic derivatives of the distance map. The correction is held within
    ``max_rotation_deg`` and ``max_translation_m`` per axis. ``edge_offset`` places the lidar edge points as
    :func:`lidar_depth_edges` does; :func:`profile_edge_offset` estimates it from the frames themselves.
    ``distances`` are the frames' edge-distance maps, if already computed (for repeated refinements of the same
    frames): per frame an (H, W) map of :func:`image_edge_distance` or a (K, H, W) stack of
    :func:`image_edge_distances`; they then stand for ``edge_fraction``.

    A stage's result is kept only if it does not raise the cost on the last stage's map, so that a coarse map
    whose minimum sits off the fine one's cannot pull a good start away.

    Returns (camera_from_lidar, info: the edge-alignment scores of :func:`edge_alignment_score` before and after
    on 1.5 px closeness maps (averaged over the thresholds), each stage's cost and whether it was kept, the final
    cost on the last stage's map, the correction (rad, m))."""
    if not frames:
        raise ValueError("the targetless refinement needs at least one frame (image and scan)")
    edges = [lidar_depth_edges(f.points_in_lidar, min_jump_m, edge_offset=edge_offset) for f in frames]
    if sum(len(p) for p, _ in edges) < 100:
        raise ValueError(
            "too few lidar depth edges in the scans (need 100 or more) for the targetless refinement"
        )
    t0 = np.asarray(initial_camera_from_lidar, dtype=np.float64)
    if distances is None:
        distances = _distance_stacks(frames, edge_fraction, schedule)
    elif len(distances) != len(frames):
        raise ValueError(f"{len(distances)} edge-distance maps for {len(frames)} frames")
    # the maps derived from the distances (closeness, each scale's) are made once per refinement, or once for
    # all the refinements that share the distances (_share_distances)
    shared = distances if isinstance(distances, _SharedDistances) else _SharedDistances(distances)
    objective = _EdgeObjective(frames, edges, shared, t0)
    bounds = np.array([np.radians(max_rotation_deg)] * 3 + [max_translation_m] * 3)
    if shared.closeness is None:
        shared.closeness = [np.exp(-d / 1.5).mean(0).astype(np.float32) for d in objective.distances]
    closeness = shared.closeness
    info: dict = {"start_score": edge_alignment_score(t0, frames, closeness, edges), "stages": []}
    # a stage is kept only if it does not raise the cost on the last stage's (finest) map: a coarse map's
    # minimum can sit off the fine one's (clutter blurred in), and must not pull a good start away
    finest = _EdgeObjective(frames, edges, shared, t0)
    finest.set_scale(schedule[-1][0], shared.at_scale)
    x = np.zeros(6)
    finest_cost = finest.terms(x)[0]
    for scale, axes in schedule:
        objective.set_scale(scale, shared.at_scale)
        cand, cost = _refine(objective, x, axes, bounds)
        cand_finest = finest.terms(cand)[0]
        kept = cand_finest <= finest_cost
        if kept:
            x, finest_cost = cand, cand_finest
        info["stages"].append({"scale_px": scale, "axes": list(axes), "cost": cost, "kept": bool(kept)})
    info["cost"] = float(finest_cost)
    est = _perturb(t0, x)
    info["final_score"] = edge_alignment_score(est, frames, closeness, edges)
    info["correction_rad_m"] = x.tolist()
    return est, info


class _SharedDistances(list):
    """The frames' edge-distance maps, with the maps a refinement derives from them, kept for the next refinement
    of the same frames: ``closeness`` (the score's maps) and ``at_scale`` (scale -> :func:`_distance_at_scale` of
    each frame's stack)."""

    def __init__(self, maps):
        super().__init__(maps)
        self.closeness: list | None = None
        self.at_scale: dict = {}


def _share_distances(frames, refine_kw: dict) -> None:
    """Compute the frames' edge-distance maps once into ``refine_kw`` for repeated refinements of them (given ones
    are kept), so that the maps derived from them are computed once too."""
    if refine_kw.get("distances") is None:
        refine_kw["distances"] = _distance_stacks(
            frames,
            refine_kw.get("edge_fraction", DEFAULT_EDGE_FRACTIONS),
            refine_kw.get("schedule", DEFAULT_SCHEDULE),
        )
    if not isinstance(refine_kw["distances"], _SharedDistances):
        refine_kw["distances"] = _SharedDistances(refine_kw["distances"])


def profile_edge_offset(
    frames: list[EdgeFrame],
    initial_camera_from_lidar: np.ndarray,
    offsets=tuple(np.arange(-0.5, 0.751, 0.125)),
    progress=None,
    **refine_kw,
) -> tuple[float, np.ndarray, dict, list[dict]]:
    """Estimate the lidar's edge offset (see :func:`lidar_depth_edges`) with the extrinsics: refine once per
    candidate offset and keep the one whose final alignment cost (on the finest map) is lowest. Every candidate
    scores the same edge points with the same weights, only placed differently, so the costs compare.

    ``progress``, if given, is called with each finished candidate's row. Returns (best offset,
    camera_from_lidar refined with it, its info, rows: {offset, cost, correction_rad_m} per candidate)."""
    rows, best = [], None
    _share_distances(frames, refine_kw)
    for off in offsets:
        est, info = refine_lidar_by_edges(
            frames, initial_camera_from_lidar, edge_offset=float(off), **refine_kw
        )
        row = {
            "offset": float(off),
            "cost": info["cost"],
            "correction_rad_m": info["correction_rad_m"],
        }
        rows.append(row)
        if progress is not None:
            progress(row)
        if best is None or row["cost"] < best[0]["cost"]:
            best = (row, est, info)
    if best is None:
        raise ValueError("profile_edge_offset needs at least one candidate offset")
    return best[0]["offset"], best[1], best[2], rows


def refine_lidar_with_restarts(
    frames: list[EdgeFrame],
    initial_camera_from_lidar: np.ndarray,
    restarts: int = 8,
    translation_m: float = 0.05,
    rotation_deg: float = 1.0,
    seed: int = 7,
    equal_cost_fraction: float = 1e-3,
    progress=None,
    **refine_kw,
) -> tuple[np.ndarray, dict]:
    """The targetless refinement with its repeatability on these frames: refine from the start and from
    ``restarts`` starts perturbed by ``translation_m`` and ``rotation_deg`` (:func:`equal_axis_perturbations`),
    and keep the end with the lowest final cost.

    Ends whose cost is within ``equal_cost_fraction`` of the kept one's explain the frames equally well; their
    spread is what the frames pin down. Where the cost has several nearly equal minima (on the two KITTI frames
    and a single 6 % edge threshold, two along the lateral/yaw valley, 1.1 cm apart and 0.007 % in cost;
    averaging the thresholds merged them, spread 0.08 cm), a correction smaller than that spread is no evidence
    of drift. Costlier ends are starts that fell into a wrong minimum (on KITTI frame 0 alone, 0.15 % and more
    above the kept cost, 10-26 cm away). ``progress``, if given, is called with each
    finished (camera_from_lidar, info).

    Returns (camera_from_lidar of the kept end, its info from :func:`refine_lidar_by_edges` plus ``ends``: per
    start {camera_from_lidar, cost, equal (bool), translation_m (3,) and rotation_deg (3,) from the kept end per
    axis, as :func:`pose_errors_by_axis` gives them}, and ``spread_translation_m`` / ``spread_rotation_deg``:
    each axis's range (max - min) over the equally cheap ends)."""
    if restarts < 0:
        raise ValueError(f"restarts must be 0 or more, got {restarts}")
    _share_distances(frames, refine_kw)
    t0 = np.asarray(initial_camera_from_lidar, dtype=np.float64)
    starts = [t0] + [p @ t0 for p in equal_axis_perturbations(restarts, seed, translation_m, rotation_deg)]
    runs = []
    for start in starts:
        runs.append(refine_lidar_by_edges(frames, start, **refine_kw))
        if progress is not None:
            progress(runs[-1])
    est, info = min(runs, key=lambda r: r[1]["cost"])
    ends = []
    for e, i in runs:
        dt, dr = pose_errors_by_axis(e, est)
        equal = bool(i["cost"] <= info["cost"] + equal_cost_fraction * abs(info["cost"]))
        ends.append(
            {
                "camera_from_lidar": e,
                "cost": i["cost"],
                "equal": equal,
                "translation_m": dt,
                "rotation_deg": dr,
            }
        )
    dts = np.array([e["translation_m"] for e in ends if e["equal"]])
    drs = np.array([e["rotation_deg"] for e in ends if e["equal"]])
    info = {
        **info,
        "ends": ends,
        "spread_translation_m": dts.max(axis=0) - dts.min(axis=0),
        "spread_rotation_deg": drs.max(axis=0) - drs.min(axis=0),
    }
    return est, info


def pose_errors_by_axis(estimate: np.ndarray, reference: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Per-axis errors of ``estimate`` against ``reference`` (both target_from_source): translation (3,) in metres
    and the rotation vector of ``estimate @ reference^-1`` (3,) in degrees, both in the target frame."""
    return estimate[:3, 3] - reference[:3, 3], np.degrees(
        rvec_from_rotation(estimate[:3, :3] @ reference[:3, :3].T)
    )


def equal_axis_perturbations(
    count: int = 8, seed: int = 7, translation_m: float = 0.05, rotation_deg: float = 1.0
) -> list[np.ndarray]:
    """Fixed test perturbations (4x4, to left-multiply a ``camera_from_lidar``) whose translation and rotation
    norms are ``translation_m`` and ``rotation_deg``, split equally over the three axes (2.89 cm and 0.577
    degrees on every axis for 5 cm and 1 degree), so that 'closer than the perturbation on every axis' asks for
    something on every axis: the 8 translation sign patterns in turn, the rotation signs drawn with ``seed``."""
    import itertools

    rng = np.random.default_rng(seed)
    patterns = np.array(list(itertools.product((-1.0, 1.0), repeat=3)))
    return [
        as_transform(
            rotation_from_rvec(patterns[rng.integers(8)] * np.radians(rotation_deg) / np.sqrt(3)),
            patterns[k % 8] * translation_m / np.sqrt(3),
        )
        for k in range(count)
    ]
