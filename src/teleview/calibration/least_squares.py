"""The calibration's one least-squares solver: Levenberg-Marquardt on normal equations, and the sparse Jacobian by
coloured central differences it is fed with.

Every refinement in calibration/ (the board bundle adjustment, the bundle adjustment of feature tracks, the
targetless lidar-camera refinement) is this loop with its own linear system: dense normal equations, a Schur
complement that eliminates the scene points, or the 6x6 system of a robust edge-alignment cost. The problem
supplies three callables:

- ``evaluate(x) -> (cost, state)``: the cost at ``x`` (and whatever the linearisation needs from that evaluation);
- ``linearise(x, state) -> system``: the linear system at an accepted ``x``;
- ``solve(system, lam) -> step``: the damped Gauss-Newton step (``numpy.linalg.LinAlgError``: damped more).

Why not ``scipy.optimize.least_squares`` with a ``jac_sparsity`` pattern: on the same residuals and the same
start it reaches the same optimum but takes longer on every problem here (``benchmarks/bench_least_squares.py``
measures both, ``benchmarks/results/least_squares.json``); its trust-region solver factors a sparse system where
these problems have a few hundred parameters (dense is faster) or a block structure (the Schur complement), and
the edge-alignment cost is not a sum of squares at all. The one small dense fit (the six parameters of the
target-based lidar-camera calibration, ``lidar_camera.calibrate_lidar_from_planes``) is scipy's MINPACK.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np

__all__ = ["LMSettings", "levenberg_marquardt", "damped_step", "sparse_jacobian"]


@dataclass(frozen=True)
class LMSettings:
    """The damping schedule: start at ``lam``; a rejected step multiplies it by ``up`` (at most ``max_tries`` times
    per iteration, and never beyond ``lam_max``), an accepted one divides it by ``down`` (not below ``lam_min``)."""

    max_iter: int = 100
    lam: float = 1e-3
    up: float = 10.0
    down: float = 10.0
    lam_min: float = 1e-9
    lam_max: float = 1e10
    max_tries: int | None = None


def damped_step(a: np.ndarray, g: np.ndarray, lam: float) -> np.ndarray:
    """The Levenberg-Marquardt step ``-(A + lam diag(A))^-1 g`` of the dense normal equations ``A`` (J^T J),
    ``g`` (J^T r); the diagonal is floored at 1e-12 so that a parameter no residual sees stays put."""
    return -np.linalg.solve(a + lam * np.diag(np.maximum(np.diag(a), 1e-12)), g)


def levenberg_marquardt(
    x: np.ndarray,
    evaluate: Callable[[np.ndarray], tuple[float, object]],
    linearise: Callable[[np.ndarray, object], object],
    solve: Callable[[object, float], np.ndarray],
    settings: LMSettings = LMSettings(),
    project: Callable[[np.ndarray, np.ndarray], np.ndarray] | None = None,
    converged: Callable[[float, float, np.ndarray, np.ndarray], bool] | None = None,
) -> tuple[np.ndarray, float, object]:
    """Minimise ``evaluate``'s cost from ``x``; returns (x, cost, the state of that evaluation).

    ``project(x, step)``: the candidate for a step (default ``x + step``; for example clipped to bounds).
    ``converged(cost, new_cost, step, new_x)``: stop after this accepted step. The loop also stops when no
    damping within the schedule lowers the cost, and after ``settings.max_iter`` iterations.
    """
    s = settings
    lam = s.lam
    cost, state = evaluate(x)
    for _ in range(s.max_iter):
        system = linearise(x, state)
        accepted = None
        tries = 0
        while lam < s.lam_max and (s.max_tries is None or tries < s.max_tries):
            tries += 1
            try:
                step = solve(system, lam)
            except np.linalg.LinAlgError:
                lam *= s.up
                continue
            cand = x + step if project is None else project(x, step)
            c_new, s_new = evaluate(cand)
            if np.isfinite(c_new) and c_new < cost:
                accepted = (cand, c_new, s_new, step)
                break
            lam *= s.up
        if accepted is None:
            break
        cand, c_new, s_new, step = accepted
        done = converged is not None and converged(cost, c_new, step, cand)
        x, cost, state = cand, c_new, s_new
        lam = max(lam / s.down, s.lam_min)
        if done:
            break
    return x, cost, state


def sparse_jacobian(fun, x: np.ndarray, rows: np.ndarray, cols: np.ndarray, colours: np.ndarray, size: int):
    """The Jacobian of ``fun`` at ``x`` (scipy CSR, nonzeros at ``rows``, ``cols``) by central differences, one pair
    of evaluations per colour: parameters of one colour never touch the same residual."""
    from scipy.sparse import csr_matrix

    h = 1e-6 * (1.0 + np.abs(x))
    vals = np.empty(len(rows))
    for c in np.unique(colours):
        sel = colours == c
        step = np.where(sel, h, 0.0)
        diff = (fun(x + step) - fun(x - step)) / 2
        entries = sel[cols]
        vals[entries] = diff[rows[entries]] / h[cols[entries]]
    n_res = int(rows.max()) + 1
    return csr_matrix((vals, (rows, cols)), shape=(n_res, size))
