"""Joint bundle adjustment over cameras, rig positions and board poses (Levenberg-Marquardt, sparse Jacobian).

Every view ``v`` is one image of one board placement. Its board-to-camera transform is the chain

    camera_from_board[v] = camera_from_rig[mount[v]] @ rig_from_world[station[v]] @ world_from_board[board[v]]

which covers the usual cases with one structure:

- one camera: one mount, one station, a board pose per image;
- fixed stereo / multi-camera rigs: a mount per camera, one station, a board pose per simultaneous capture;
- the rig constraint (cameras rigidly mounted on a moving rig, as on the thesis's dolly): a mount per physical
  camera, a station per rig position, a board pose per board placement;
- "every view its own camera": a mount per view, one station.

The gauge is fixed by ``camera_from_rig[0] = I`` and ``rig_from_world[0] = I``: the world frame is mount 0 at
station 0. Each view's intrinsics come from its intrinsic group ``group[v]`` (a physical camera). Transforms are
4x4 float64, metres; residuals are pixels.

State vector: the free intrinsic parameters of each group (``free`` masks the layout's parameters; the others keep
their start values), then mounts 1.., stations 1.., boards 0.., six numbers each (rotation vector, translation).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teleview.geometry import invert, rotation_from_rvec, rvec_from_rotation

from .least_squares import LMSettings, damped_step, levenberg_marquardt, sparse_jacobian
from .models import n_params, param_names, project_camera_frame

__all__ = ["BundleProblem", "BundleResult", "bundle_adjust", "rodrigues_batch", "average_transforms"]


def rodrigues_batch(rvecs: np.ndarray) -> np.ndarray:
    """(K, 3) rotation vectors (radians) to (K, 3, 3) rotation matrices (as ``cv2.Rodrigues``)."""
    r = np.asarray(rvecs, dtype=np.float64).reshape(-1, 3)
    theta = np.linalg.norm(r, axis=1)
    small = theta < 1e-12
    k = r / np.where(small, 1.0, theta)[:, None]
    kx = np.zeros((len(r), 3, 3))
    kx[:, 0, 1], kx[:, 0, 2], kx[:, 1, 2] = -k[:, 2], k[:, 1], -k[:, 0]
    kx[:, 1, 0], kx[:, 2, 0], kx[:, 2, 1] = k[:, 2], -k[:, 1], k[:, 0]
    s = np.where(small, 0.0, np.sin(theta))[:, None, None]
    c = np.where(small, 0.0, 1 - np.cos(theta))[:, None, None]
    out = np.eye(3) + s * kx + c * (kx @ kx)
    if np.any(small):  # first order for tiny angles
        rs = r[small]
        w = np.zeros((len(rs), 3, 3))
        w[:, 0, 1], w[:, 0, 2], w[:, 1, 2] = -rs[:, 2], rs[:, 1], -rs[:, 0]
        w[:, 1, 0], w[:, 2, 0], w[:, 2, 1] = rs[:, 2], -rs[:, 1], rs[:, 0]
        out[small] = np.eye(3) + w
    return out


def _pose_vec(t: np.ndarray) -> np.ndarray:
    return np.concatenate([rvec_from_rotation(t[:3, :3]), t[:3, 3]])


def _pose_mat(v: np.ndarray) -> np.ndarray:
    t = np.eye(4)
    t[:3, :3] = rotation_from_rvec(v[:3])
    t[:3, 3] = v[3:]
    return t


def average_transforms(transforms) -> np.ndarray:
    """Chordal mean of rigid transforms: rotation matrices averaged and projected onto SO(3), translations averaged."""
    ts = np.asarray(list(transforms), dtype=np.float64)
    u, _, vt = np.linalg.svd(ts[:, :3, :3].mean(axis=0))
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    out = np.eye(4)
    out[:3, :3] = r
    out[:3, 3] = ts[:, :3, 3].mean(axis=0)
    return out


@dataclass
class BundleProblem:
    """Observations and their structure. ``object_points[v]`` (N_v, 3) metres in the board frame,
    ``image_points[v]`` (N_v, 2) pixels; ``group``, ``mount``, ``station``, ``board`` are (V,) integer indices."""

    model: str
    object_points: list[np.ndarray]
    image_points: list[np.ndarray]
    group: np.ndarray
    mount: np.ndarray
    station: np.ndarray
    board: np.ndarray

    def __post_init__(self) -> None:
        v = len(self.object_points)
        if len(self.image_points) != v:
            raise ValueError(f"{v} object-point sets but {len(self.image_points)} image-point sets")
        for name in ("group", "mount", "station", "board"):
            a = np.asarray(getattr(self, name), dtype=np.int64).reshape(-1)
            if a.size != v:
                raise ValueError(f"{name}: expected {v} indices (one per view), got {a.size}")
            setattr(self, name, a)
        for i, (o, p) in enumerate(zip(self.object_points, self.image_points, strict=True)):
            if o.shape[0] != p.shape[0] or o.shape[1:] != (3,) or p.shape[1:] != (2,):
                raise ValueError(
                    f"view {i}: object points {o.shape} and image points {p.shape} do not match as (N, 3) and (N, 2)"
                )

    @property
    def n_groups(self) -> int:
        return int(self.group.max()) + 1

    @property
    def n_mounts(self) -> int:
        return int(self.mount.max()) + 1

    @property
    def n_stations(self) -> int:
        return int(self.station.max()) + 1

    @property
    def n_boards(self) -> int:
        return int(self.board.max()) + 1


@dataclass
class BundleResult:
    """The solution. ``intrinsics`` (G, P); ``camera_from_rig`` (M, 4, 4); ``rig_from_world`` (S, 4, 4);
    ``world_from_board`` (F, 4, 4); ``residuals_px`` per view (N_v, 2) (observed minus projected, NaN-free);
    ``inliers`` per view (N_v,) bool; ``covariance`` of the free parameters (in ``param_labels`` order);
    ``sigma_px`` the residual standard deviation the covariance is scaled with; ``free`` (P,) bool, the intrinsic
    parameters that were solved for (the others were held at their start values)."""

    model: str
    intrinsics: np.ndarray
    camera_from_rig: np.ndarray
    rig_from_world: np.ndarray
    world_from_board: np.ndarray
    residuals_px: list[np.ndarray]
    inliers: list[np.ndarray]
    covariance: np.ndarray
    param_labels: list[str]
    sigma_px: float
    rms_px: float
    n_outliers: int
    cost_history: list[float] = field(default_factory=list)
    free: np.ndarray | None = None

    def _free(self) -> np.ndarray:
        n = self.intrinsics.shape[1]
        return np.ones(n, dtype=bool) if self.free is None else np.asarray(self.free, dtype=bool)

    def camera_from_board(self, problem: BundleProblem, view: int) -> np.ndarray:
        return (
            self.camera_from_rig[problem.mount[view]]
            @ self.rig_from_world[problem.station[view]]
            @ self.world_from_board[problem.board[view]]
        )

    def intrinsic_std(self, group: int) -> np.ndarray:
        """Standard deviations of group ``group``'s intrinsic parameters (same order as the parameter vector;
        0 for a held parameter)."""
        return np.sqrt(np.clip(np.diag(self.intrinsic_covariance(group)), 0, None))

    def intrinsic_covariance(self, group: int) -> np.ndarray:
        """(P, P) covariance of group ``group``'s intrinsic parameters (rows and columns of held ones are 0)."""
        free = self._free()
        n, k = free.size, int(free.sum())
        out = np.zeros((n, n))
        out[np.ix_(free, free)] = self.covariance[group * k : (group + 1) * k, group * k : (group + 1) * k]
        return out

    def pose_std(self, kind: str, index: int) -> np.ndarray | None:
        """Standard deviations (rx, ry, rz rad, tx, ty, tz m) of a free pose (kind 'mount', 'station', 'board')."""
        prefix = f"{kind}{index}."
        idx = [i for i, lab in enumerate(self.param_labels) if lab.startswith(prefix)]
        if not idx:
            return None
        return np.sqrt(np.clip(np.diag(self.covariance)[idx], 0, None))


class _Layout:
    """Where each block of parameters sits in the flat vector."""

    def __init__(self, problem: BundleProblem, free: np.ndarray | None = None):
        self.free = (
            np.ones(n_params(problem.model), dtype=bool) if free is None else np.asarray(free, dtype=bool)
        )
        if self.free.shape != (n_params(problem.model),):
            raise ValueError(f"free: expected {n_params(problem.model)} flags, got shape {self.free.shape}")
        self.n_intr = int(self.free.sum())
        g, m, s, f = problem.n_groups, problem.n_mounts, problem.n_stations, problem.n_boards
        self.g, self.m, self.s, self.f = g, m, s, f
        self.o_intr = 0
        self.o_mount = g * self.n_intr  # mounts 1..m-1
        self.o_station = self.o_mount + 6 * (m - 1)  # stations 1..s-1
        self.o_board = self.o_station + 6 * (s - 1)
        self.size = self.o_board + 6 * f
        names = [n for n, f in zip(param_names(problem.model), self.free, strict=True) if f]
        self.labels = [f"group{i}.{n}" for i in range(g) for n in names]
        pose = ("rx", "ry", "rz", "tx", "ty", "tz")
        self.labels += [f"mount{i}.{n}" for i in range(1, m) for n in pose]
        self.labels += [f"station{i}.{n}" for i in range(1, s) for n in pose]
        self.labels += [f"board{i}.{n}" for i in range(f) for n in pose]

    def pack(self, intr, mounts, stations, boards) -> np.ndarray:
        x = np.zeros(self.size)
        x[: self.o_mount] = np.asarray(intr)[:, self.free].ravel()
        for i in range(1, self.m):
            x[self.o_mount + 6 * (i - 1) : self.o_mount + 6 * i] = _pose_vec(mounts[i])
        for i in range(1, self.s):
            x[self.o_station + 6 * (i - 1) : self.o_station + 6 * i] = _pose_vec(stations[i])
        for i in range(self.f):
            x[self.o_board + 6 * i : self.o_board + 6 * (i + 1)] = _pose_vec(boards[i])
        return x

    def poses(self, x: np.ndarray, start: int, count: int, fixed_first: bool):
        """(count, 3, 3) rotations and (count, 3) translations of a pose block."""
        v = np.zeros((count, 6))
        if fixed_first:
            v[1:] = x[start : start + 6 * (count - 1)].reshape(-1, 6)
        else:
            v[:] = x[start : start + 6 * count].reshape(-1, 6)
        return rodrigues_batch(v[:, :3]), v[:, 3:]

    def intrinsics(self, x: np.ndarray, template: np.ndarray) -> np.ndarray:
        """(G, P) intrinsics: ``template`` with the free parameters taken from ``x``."""
        intr = np.array(template, dtype=np.float64)
        intr[:, self.free] = x[: self.o_mount].reshape(self.g, self.n_intr)
        return intr

    def unpack(self, x: np.ndarray, template: np.ndarray):
        intr = self.intrinsics(x, template)
        out = []
        for start, count, fixed in (
            (self.o_mount, self.m, True),
            (self.o_station, self.s, True),
            (self.o_board, self.f, False),
        ):
            r, t = self.poses(x, start, count, fixed)
            mats = np.tile(np.eye(4), (count, 1, 1))
            mats[:, :3, :3], mats[:, :3, 3] = r, t
            out.append(mats)
        return intr, out[0], out[1], out[2]


def _view_transforms(layout: _Layout, problem: BundleProblem, x: np.ndarray):
    rm, tm = layout.poses(x, layout.o_mount, layout.m, True)
    rs, ts = layout.poses(x, layout.o_station, layout.s, True)
    rb, tb = layout.poses(x, layout.o_board, layout.f, False)
    m, s, b = problem.mount, problem.station, problem.board
    # camera_from_board = M S B
    r_sb = rs[s] @ rb[b]
    t_sb = np.einsum("vij,vj->vi", rs[s], tb[b]) + ts[s]
    r = rm[m] @ r_sb
    t = np.einsum("vij,vj->vi", rm[m], t_sb) + tm[m]
    return r, t


def bundle_adjust(
    problem: BundleProblem,
    intrinsics: np.ndarray,
    camera_from_rig: np.ndarray,
    rig_from_world: np.ndarray,
    world_from_board: np.ndarray,
    reject_outliers: bool = True,
    outlier_threshold: float = 5.0,
    max_rounds: int = 4,
    free: np.ndarray | None = None,
) -> BundleResult:
    """Refine all parameters from initial values; with ``reject_outliers``, corners whose residual exceeds
    ``outlier_threshold`` times the robust residual scale (1.4826 MAD) are dropped and the solve repeated.
    ``free`` (P,) bool picks the intrinsic parameters solved for (default all); the others keep their values in
    ``intrinsics``."""
    layout = _Layout(problem, free)
    template = np.array(intrinsics, dtype=np.float64).reshape(layout.g, -1)
    obj = np.concatenate(problem.object_points)
    img = np.concatenate(problem.image_points)
    counts = np.array([len(o) for o in problem.object_points])
    view_of_point = np.repeat(np.arange(len(counts)), counts)
    inlier = np.ones(len(obj), dtype=bool)
    x = layout.pack(intrinsics, camera_from_rig, rig_from_world, world_from_board)

    def residual_all(x: np.ndarray) -> np.ndarray:
        r, t = _view_transforms(layout, problem, x)
        pc = np.einsum("nij,nj->ni", r[view_of_point], obj) + t[view_of_point]
        intr = layout.intrinsics(x, template)
        proj = project_camera_frame(pc, intr[problem.group[view_of_point]], problem.model)
        return proj - img

    history: list[float] = []
    colours = _colours(layout)
    for _round in range(max_rounds):
        idx = np.flatnonzero(inlier)
        rows, cols = _structure(layout, problem, view_of_point[idx])

        def fun(x: np.ndarray, idx=idx) -> np.ndarray:
            return np.nan_to_num(residual_all(x)[idx], nan=1e6).ravel()

        x, jac, cost = _solve(fun, x, rows, cols, colours, layout.size)
        history.append(cost)
        if not reject_outliers or _round == max_rounds - 1:
            break
        res = residual_all(x)
        norm = np.linalg.norm(res, axis=1)
        comp = res[inlier].ravel()
        scale = 1.4826 * np.median(np.abs(comp - np.median(comp)))
        new_inlier = norm <= outlier_threshold * max(scale, 1e-3) * np.sqrt(2)
        if np.array_equal(new_inlier, inlier):
            break
        inlier = new_inlier
        if inlier.sum() < 0.5 * len(inlier):
            raise ValueError(
                "outlier rejection would drop more than half the corners: the data or the start is wrong"
            )

    res = residual_all(x)
    idx = np.flatnonzero(inlier)
    dof = 2 * len(idx) - layout.size
    ssr = float(np.sum(res[idx] ** 2))
    sigma = np.sqrt(ssr / max(dof, 1))
    jtj = (jac.T @ jac).toarray()
    cov = np.linalg.pinv(jtj, rcond=1e-15, hermitian=True) * sigma**2
    n_out = int((~inlier).sum())
    intr, mounts, stations, boards = layout.unpack(x, template)
    split = np.cumsum(counts)[:-1]
    return BundleResult(
        problem.model,
        intr,
        mounts,
        stations,
        boards,
        np.split(res, split),
        np.split(inlier, split),
        cov,
        layout.labels,
        float(sigma),
        float(np.sqrt(ssr / len(idx))),
        n_out,
        history,
        layout.free.copy(),
    )


def _structure(layout: _Layout, problem: BundleProblem, view_of_point: np.ndarray):
    """Row and column indices of the Jacobian's non-zeros (two residual rows per corner)."""
    n = len(view_of_point)
    pts = np.arange(n)
    g = problem.group[view_of_point]
    m = problem.mount[view_of_point]
    s = problem.station[view_of_point]
    b = problem.board[view_of_point]
    rows, cols = [], []
    blocks = [(pts, layout.o_intr + g * layout.n_intr, layout.n_intr)]
    sel = m > 0
    blocks.append((pts[sel], layout.o_mount + 6 * (m[sel] - 1), 6))
    sel = s > 0
    blocks.append((pts[sel], layout.o_station + 6 * (s[sel] - 1), 6))
    blocks.append((pts, layout.o_board + 6 * b, 6))
    for p, base, width in blocks:
        for k in range(width):
            for comp in (0, 1):
                rows.append(2 * p + comp)
                cols.append(base + k)
    return np.concatenate(rows), np.concatenate(cols)


def _colours(layout: _Layout) -> np.ndarray:
    """Colour of each parameter: parameters of one colour never act on the same residual (the same parameter of
    different groups / mounts / stations / boards), so one function evaluation differentiates them all."""
    col = np.zeros(layout.size, dtype=np.int64)
    n = layout.n_intr
    col[: layout.o_mount] = np.tile(np.arange(n), layout.g)
    col[layout.o_mount : layout.o_station] = n + np.tile(np.arange(6), layout.m - 1)
    col[layout.o_station : layout.o_board] = n + 6 + np.tile(np.arange(6), layout.s - 1)
    col[layout.o_board :] = n + 12 + np.tile(np.arange(6), layout.f)
    return col


def _solve(fun, x, rows, cols, colours, size, max_iter: int = 100):
    """Levenberg-Marquardt on the dense normal equations (parameters number hundreds, residuals thousands): the
    solution, the Jacobian there and the cost."""
    kept: dict = {}

    def evaluate(x):
        r = fun(x)
        return float(r @ r), r

    def linearise(x, r):
        jac = sparse_jacobian(fun, x, rows, cols, colours, size)
        kept["x"], kept["jac"] = x, jac
        return (jac.T @ jac).toarray(), jac.T @ r

    def converged(cost, new_cost, step, new_x):
        return cost - new_cost < 1e-14 * cost or np.max(np.abs(step) / (1.0 + np.abs(new_x))) < 1e-12

    x, cost, _ = levenberg_marquardt(
        x, evaluate, linearise, lambda ag, lam: damped_step(*ag, lam), LMSettings(max_iter=max_iter), None, converged
    )
    jac = kept["jac"] if kept.get("x") is x else sparse_jacobian(fun, x, rows, cols, colours, size)
    return x, jac, cost


def initial_chain(
    problem: BundleProblem, camera_from_board: list[np.ndarray]
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Start values of mounts, stations and boards from each view's own board pose (``solvePnP`` or
    ``calibrateCamera``), by propagating through views that link a known and an unknown block (chordal means)."""
    m_known: dict[int, np.ndarray] = {0: np.eye(4)}
    s_known: dict[int, np.ndarray] = {0: np.eye(4)}
    b_known: dict[int, np.ndarray] = {}
    views = range(len(camera_from_board))
    for _ in range(4 * (problem.n_mounts + problem.n_stations + problem.n_boards)):
        progress = False
        cand_b: dict[int, list] = {}
        cand_s: dict[int, list] = {}
        cand_m: dict[int, list] = {}
        for v in views:
            mi, si, bi = int(problem.mount[v]), int(problem.station[v]), int(problem.board[v])
            t = camera_from_board[v]
            if mi in m_known and si in s_known and bi not in b_known:
                cand_b.setdefault(bi, []).append(invert(m_known[mi] @ s_known[si]) @ t)
            elif mi in m_known and bi in b_known and si not in s_known:
                cand_s.setdefault(si, []).append(invert(m_known[mi]) @ t @ invert(b_known[bi]))
            elif si in s_known and bi in b_known and mi not in m_known:
                cand_m.setdefault(mi, []).append(t @ invert(s_known[si] @ b_known[bi]))
        for src, dst in ((cand_b, b_known), (cand_s, s_known), (cand_m, m_known)):
            for k, lst in src.items():
                dst[k] = average_transforms(lst)
                progress = True
        if not progress:
            break
    for label, known, count in (
        ("mount", m_known, problem.n_mounts),
        ("station", s_known, problem.n_stations),
        ("board", b_known, problem.n_boards),
    ):
        missing = sorted(set(range(count)) - set(known))
        if missing:
            raise ValueError(f"{label}(s) {missing} are not linked to the rest through any shared board view")
    stack = lambda d, n: np.stack([d[i] for i in range(n)])  # noqa: E731
    return (
        stack(m_known, problem.n_mounts),
        stack(s_known, problem.n_stations),
        stack(b_known, problem.n_boards),
    )
