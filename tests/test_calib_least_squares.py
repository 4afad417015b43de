"""The calibration's Levenberg-Marquardt loop and coloured Jacobian against scipy (the oracle)."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.optimize import approx_fprime, least_squares

from teleview.calibration.least_squares import LMSettings, damped_step, levenberg_marquardt, sparse_jacobian


def _decays(rng):
    """Residuals of fitting a sum of two exponential decays to noisy samples (a classic nonlinear fit)."""
    t = np.linspace(0, 4, 60)
    truth = np.array([2.0, 1.3, 0.7, 0.25])
    y = truth[0] * np.exp(-truth[1] * t) + truth[2] * np.exp(-truth[3] * t) + rng.normal(0, 0.01, t.size)

    def fun(p):
        return p[0] * np.exp(-p[1] * t) + p[2] * np.exp(-p[3] * t) - y

    return fun


def _dense_problem(fun):
    def evaluate(x):
        r = fun(x)
        return float(r @ r), r

    def linearise(x, r):
        jac = np.array([approx_fprime(x, lambda p, i=i: fun(p)[i], 1e-7) for i in range(r.size)])
        return jac.T @ jac, jac.T @ r

    return evaluate, linearise


def test_reaches_scipys_optimum_on_a_nonlinear_fit(rng):
    fun = _decays(rng)
    start = np.array([1.0, 1.0, 1.0, 0.1])
    evaluate, linearise = _dense_problem(fun)
    x, cost, r = levenberg_marquardt(
        start, evaluate, linearise, lambda ag, lam: damped_step(*ag, lam), LMSettings(max_iter=200)
    )
    ref = least_squares(fun, start, method="lm", xtol=1e-15, ftol=1e-15)  # MINPACK
    assert cost == pytest.approx(float(ref.fun @ ref.fun), rel=1e-6)
    np.testing.assert_allclose(x, ref.x, rtol=1e-4)
    np.testing.assert_array_equal(r, fun(x))  # the state handed back is the evaluation at x


def test_every_candidate_is_the_projected_step(rng):
    fun = _decays(rng)
    evaluate, linearise = _dense_problem(fun)
    seen = []

    def watched(x):
        seen.append(x.copy())
        return evaluate(x)

    cap = np.array([3.0, 3.0, 3.0, 0.2])  # the decay rate 0.25 lies beyond: the steps run into the cap
    start = np.array([1.0, 1.0, 1.0, 0.1])
    x, cost, _ = levenberg_marquardt(
        start,
        watched,
        linearise,
        lambda ag, lam: damped_step(*ag, lam),
        LMSettings(max_iter=200),
        project=lambda x, step: np.clip(x + step, -cap, cap),
    )
    assert len(seen) > 3 and all(np.all(np.abs(p) <= cap) for p in seen)
    assert x[3] == pytest.approx(0.2) and cost < evaluate(start)[0] / 10


def test_no_step_that_lowers_the_cost_leaves_the_start_unchanged():
    calls = []

    def evaluate(x):
        calls.append(x.copy())
        return float(x @ x), None

    start = np.zeros(2)  # already the minimum: every step is rejected until the damping runs out
    x, cost, _ = levenberg_marquardt(
        start,
        evaluate,
        lambda x, s: (np.eye(2), np.array([1.0, -1.0])),
        lambda ag, lam: damped_step(*ag, lam),
        LMSettings(max_tries=5),
    )
    assert x is start and cost == 0.0
    assert len(calls) == 1 + 5


def test_a_singular_system_is_damped_rather_than_raised():
    def solve(system, lam):
        if lam < 1.0:
            raise np.linalg.LinAlgError("singular")
        return -system / (1.0 + lam)

    x, cost, _ = levenberg_marquardt(
        np.array([4.0]), lambda x: (float(x @ x), None), lambda x, s: 2 * x, solve, LMSettings(lam=1e-3)
    )
    assert cost < 16.0


def test_coloured_jacobian_matches_the_dense_one(rng):
    # residual i touches parameters i and i + 1 (a chain): two colours cover it
    n = 12
    a = rng.normal(size=n)

    def fun(x):
        return np.sin(x[:-1] * a[:-1]) + x[1:] ** 2

    x = rng.normal(size=n)
    rows = np.concatenate([np.arange(n - 1), np.arange(n - 1)])
    cols = np.concatenate([np.arange(n - 1), np.arange(1, n)])
    colours = np.arange(n) % 2
    jac = sparse_jacobian(fun, x, rows, cols, colours, n).toarray()
    dense = np.array([approx_fprime(x, lambda p, i=i: fun(p)[i], 1e-7) for i in range(n - 1)])
    np.testing.assert_allclose(jac, dense, atol=1e-5)
