"""The ITU-T P.913 subject model against sureal (Netflix's reference implementation, Apache-2.0), Mauchly's test
where it is undefined, and Kaplan-Meier times of attempts that missed the target against a hand-written
product-limit estimator.

Oracles: sureal's SubjectMLEModelProjectionSolver (the P.913 alternating projections) and
MaximumLikelihoodEstimationModelContentOblivious (Newton steps on the same likelihood); the Kaplan-Meier product
formula written out in plain Python."""

from __future__ import annotations

import contextlib
import io
import types

import numpy as np
import pandas as pd
import pytest

from teleview.qoe.analysis import kaplan_meier
from teleview.qoe.anova import mauchly, rm_anova
from teleview.qoe.subject_model import fit_subject_model

sureal_models = pytest.importorskip("sureal.subjective_model")
sureal_reader = pytest.importorskip("sureal.dataset_reader")

TOL = 1e-4  # the target: equal to sureal within 1e-4


def _p913_votes(rng, n_stimuli=40, n_subjects=24, repetitions=1, missing=0.05):
    """Integer votes 1..5 from psi + bias + inconsistency * N(0, 1), a share ``missing`` left out."""
    psi = rng.uniform(1.5, 4.5, n_stimuli)
    bias = rng.normal(0, 0.5, n_subjects)
    nu = rng.uniform(0.3, 1.2, n_subjects)
    x = (
        psi[:, None, None]
        + bias[None, :, None]
        + nu[None, :, None] * rng.normal(size=(n_stimuli, n_subjects, repetitions))
    )
    x = np.clip(np.rint(x), 1, 5)
    x[rng.random(x.shape) < missing] = np.nan
    return x


def _sureal(x: np.ndarray, model) -> dict:
    """Run a sureal model on votes (stimuli, subjects, repetitions), in sureal's raw data-set form."""
    n_j, n_i, n_r = x.shape
    dis = []
    for j in range(n_j):
        os_ = {}
        for i in range(n_i):
            v = [float(a) for a in x[j, i] if not np.isnan(a)]
            if v:
                os_[f"s{i:03d}"] = v if n_r > 1 else v[0]
        dis.append({"asset_id": j, "content_id": 0, "path": f"pvs{j}", "os": os_})
    ds = types.SimpleNamespace(
        dataset_name="teleview_test",
        ref_videos=[{"content_id": 0, "content_name": "c0", "path": "ref0"}],
        dis_videos=dis,
    )
    with contextlib.redirect_stdout(io.StringIO()), np.errstate(all="ignore"):
        return model(sureal_reader.RawDatasetReader(ds)).run_modeling()


@pytest.mark.parametrize("repetitions", [1, 2])
def test_subject_model_equals_sureal_projection_solver(repetitions):
    x = _p913_votes(np.random.default_rng(7 + repetitions), repetitions=repetitions)
    ref = _sureal(x, sureal_models.SubjectMLEModelProjectionSolver)
    m = fit_subject_model(x)
    assert m.converged
    np.testing.assert_allclose(m.quality, ref["quality_scores"], atol=TOL, rtol=0)
    np.testing.assert_allclose(m.bias, ref["observer_bias"], atol=TOL, rtol=0)
    np.testing.assert_allclose(m.inconsistency, ref["observer_inconsistency"], atol=TOL, rtol=0)
    np.testing.assert_allclose(m.quality_se, ref["quality_scores_std"], atol=TOL, rtol=0)
    np.testing.assert_allclose(m.bias_se, ref["observer_bias_std"], atol=TOL, rtol=0)
    lo, hi = m.quality_ci
    np.testing.assert_allclose(hi - m.quality, ref["quality_scores_ci95"][1], atol=TOL, rtol=0)
    # the comparison can fail: plain MOS is not the model's quality on this data
    assert np.max(np.abs(m.mos - np.asarray(ref["quality_scores"]))) > 20 * TOL


def test_subject_model_equals_sureal_newton_mle():
    """The same likelihood maximised by sureal's Newton steps (subject terms only) lands on the same point."""
    x = _p913_votes(np.random.default_rng(3))[:, :, 0]
    ref = _sureal(x[:, :, None], sureal_models.MaximumLikelihoodEstimationModelContentOblivious)
    m = fit_subject_model(x)
    np.testing.assert_allclose(m.quality, ref["quality_scores"], atol=TOL, rtol=0)
    np.testing.assert_allclose(m.bias, ref["observer_bias"], atol=TOL, rtol=0)
    np.testing.assert_allclose(m.inconsistency, ref["observer_inconsistency"], atol=TOL, rtol=0)


def test_subject_model_refuses_a_stimulus_without_votes():
    x = _p913_votes(np.random.default_rng(0), n_stimuli=5, n_subjects=6, missing=0.0)[:, :, 0]
    x[2] = np.nan
    with pytest.raises(ValueError, match=r"no votes for stimuli \[2\]"):
        fit_subject_model(x)


def test_the_rounding_floor_keeps_a_degenerate_subject_from_deciding_alone():
    """With a straight-liner (one participant votes 4 everywhere) and few stimuli the iteration falls into a
    degenerate maximum: some subject's residuals vanish, its weight (1 / 1e-8) decides psi alone and every interval
    has zero width. The rounding floor (a vote on an integer scale is never more precise than step / sqrt(12))
    keeps the intervals honest."""
    x = _p913_votes(np.random.default_rng(0), n_stimuli=8, n_subjects=12, missing=0.0)[:, :, 0]
    x[:, 0] = 4.0
    free = fit_subject_model(x)
    floored = fit_subject_model(x, min_inconsistency=1 / np.sqrt(12))
    assert free.inconsistency.min() < 1e-6 and np.max(free.quality_se) < 1e-3
    assert floored.inconsistency.min() == pytest.approx(1 / np.sqrt(12))
    assert np.min(floored.quality_se) > 0.1


def test_mauchly_is_nan_with_a_note_when_undefined():
    """Six levels, four participants: the contrasts' covariance (5 x 5) has rank 3, so W would be 0 and the test is
    undefined; the effect itself, its F and its Greenhouse-Geisser epsilon still are."""
    rng = np.random.default_rng(2)
    rows = [{"subj": s, "level": f"L{k}", "y": rng.normal(k * 0.3, 1)} for s in range(4) for k in range(6)]
    r = rm_anova(pd.DataFrame(rows), "y", "level", "subj")
    sph = r.effects[0].sphericity
    assert np.isnan(sph.w) and np.isnan(sph.p) and sph.holds is None
    assert "undefined" in sph.note and "4 participants" in sph.note
    assert np.isfinite(r.effects[0].f) and 0 < r.effects[0].eps_gg <= 1
    # one more participant than the effect's degrees of freedom: defined again
    t = rng.normal(size=(6, 5))
    assert np.isfinite(mauchly(t).w) and mauchly(t).note == ""


def _km_by_hand(times, censored):
    """Product-limit estimator: S(t) = prod over event times t_k <= t of (1 - d_k / n_k)."""
    pairs = sorted(zip(times, censored, strict=True))
    surv, s = [], 1.0
    for t in sorted({t for t, c in pairs if not c}):
        at_risk = sum(1 for u, _ in pairs if u >= t)
        died = sum(1 for u, c in pairs if u == t and not c)
        s *= 1 - died / at_risk
        surv.append((t, s))
    median = next((t for t, v in surv if v <= 0.5), float("inf"))
    grid = [(0.0, 1.0), *surv]
    end = max(times)
    area = sum((grid[k + 1][0] - grid[k][0]) * grid[k][1] for k in range(len(grid) - 1))
    area += (end - grid[-1][0]) * grid[-1][1]
    return median, area


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_kaplan_meier_median_and_restricted_mean_by_hand(seed):
    rng = np.random.default_rng(seed)
    t = np.round(rng.lognormal(2.5, 0.5, 30), 1)
    c = t > 20.0
    t[c] = 20.0  # not reached within 20 s
    c[rng.random(30) < 0.1] = True  # and a few stopped early
    km = kaplan_meier(t, c)
    median, area = _km_by_hand(list(t), list(c))
    assert km["median"] == pytest.approx(median)
    assert km["restricted_mean"] == pytest.approx(area, rel=1e-12)
    assert km["median_ci_low"] <= km["median"] <= km["median_ci_high"]
    # ignoring the censoring (taking 20 s as the time) would understate the median here
    assert np.median(t) <= km["median"]
