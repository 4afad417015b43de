"""The subject model of ITU-T P.913 (2021), clause 12.6: maximum likelihood estimates of each stimulus's quality,
each subject's bias and each subject's inconsistency, beside plain MOS.

Every vote is modelled as ``u[j, i, r] = psi[j] + delta[i] + nu[i] * X`` with ``X ~ N(0, 1)``: ``psi[j]`` is the
quality of stimulus j (here a condition of the study), ``delta[i]`` the bias of subject i (participant i rates
everything ``delta[i]`` higher), ``nu[i]`` the subject's inconsistency (the spread of their votes around
``psi + delta``), ``r`` a repetition. The estimates are found by P.913's alternating projections, which converge to
the maximum likelihood solution:

1. start from ``psi = `` MOS and ``delta = `` each subject's mean offset from it;
2. ``nu[i]`` = the root mean square of subject i's residuals ``u - psi - delta`` (the MLE, no n - 1);
3. ``psi[j]`` = the mean over subjects of ``u - delta``, each vote weighted by ``1 / (nu[i]^2 + 1e-8)``;
4. ``delta[i]`` = the mean over stimuli of ``u - psi``; repeat 2-4 until psi moves less than ``tol``;
5. shift so that the biases average 0 (``psi`` takes the mean bias).

Standard errors from the Fisher information: ``se(psi[j]) = 1 / sqrt(sum_i 1 / nu[i]^2)`` over the votes for j,
``se(delta[i]) = 1 / sqrt(sum_j 1 / nu[i]^2)``; the confidence interval is ``psi ± z se``. Missing votes (NaN) are
left out of every sum. This is the model and algorithm of the ``sureal`` package's
``SubjectMLEModelProjectionSolver``, its reference implementation (the tests compare against it).

One addition, ``min_inconsistency`` (0 by default, as in sureal): the likelihood grows without bound when a
subject's residuals all vanish (a participant whose few votes happen to equal psi + delta exactly would then
decide psi alone, with a zero-width interval). Votes on an integer scale carry at least the rounding error,
sd = step / sqrt(12), so the study analysis floors nu there (:data:`ROUNDING_SD`).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats as sps

__all__ = ["SubjectModel", "fit_subject_model", "subject_model_table"]

#: added to nu^2 in the weights (as sureal does), so a subject with identical residuals does not divide by zero
WEIGHT_EPSILON = 1e-8
#: the spread of rounding a vote to a whole scale point (uniform over one step): the floor of nu on integer scales
ROUNDING_SD = 1.0 / np.sqrt(12.0)


@dataclass(frozen=True)
class SubjectModel:
    """P.913 maximum likelihood estimates. Arrays follow ``stimuli`` (j) and ``subjects`` (i)."""

    stimuli: list
    subjects: list[str]
    quality: np.ndarray  # psi[j]
    quality_se: np.ndarray
    bias: np.ndarray  # delta[i]
    bias_se: np.ndarray
    inconsistency: np.ndarray  # nu[i]
    confidence: float
    iterations: int
    converged: bool
    votes: int
    missing_votes: int
    mos: np.ndarray = field(repr=False)  # plain MOS per stimulus (mean of the votes there)

    @property
    def z(self) -> float:
        return float(sps.norm.ppf(0.5 + self.confidence / 2))

    @property
    def quality_ci(self) -> tuple[np.ndarray, np.ndarray]:
        h = self.z * self.quality_se
        return self.quality - h, self.quality + h

    @property
    def max_mos_difference(self) -> float:
        """The largest |MOS - psi| over the stimuli: how much the subjects' biases move plain MOS."""
        return float(np.nanmax(np.abs(self.mos - self.quality))) if len(self.quality) else float("nan")


def fit_subject_model(
    votes: np.ndarray,
    stimuli=None,
    subjects=None,
    *,
    confidence: float = 0.95,
    tol: float = 1e-10,
    max_iter: int = 10_000,
    min_inconsistency: float = 0.0,
) -> SubjectModel:
    """Fit the P.913 subject model to ``votes`` of shape (stimuli, subjects) or (stimuli, subjects, repetitions),
    NaN where a vote is missing. Raises ValueError when a stimulus or a subject has no vote at all, or fewer than
    two subjects or stimuli remain."""
    x = np.asarray(votes, dtype=float)
    if x.ndim == 2:
        x = x[:, :, None]
    if x.ndim != 3:
        raise ValueError(f"votes must be (stimuli, subjects[, repetitions]), got shape {x.shape}")
    n_j, n_i, _ = x.shape
    stimuli = list(range(n_j)) if stimuli is None else list(stimuli)
    subjects = [str(s) for s in (range(n_i) if subjects is None else subjects)]
    if n_j < 2 or n_i < 2:
        raise ValueError(f"the subject model needs at least 2 stimuli and 2 subjects, got {n_j} and {n_i}")
    seen = ~np.isnan(x)
    empty_j = [stimuli[j] for j in np.flatnonzero(~seen.any(axis=(1, 2)))]
    empty_i = [subjects[i] for i in np.flatnonzero(~seen.any(axis=(0, 2)))]
    if empty_j or empty_i:
        raise ValueError(f"no votes for stimuli {empty_j} or subjects {empty_i}")
    if not 0 < confidence < 1:
        raise ValueError(f"confidence must be in (0, 1), got {confidence}")

    def mean_over_subjects(a):  # (J, I, R) -> (J,)
        return np.nanmean(a.reshape(n_j, -1), axis=1)

    def over_stimuli(a):  # (J, I, R) -> (J * R, I)
        return np.moveaxis(a, 2, 1).reshape(-1, n_i)

    mos = mean_over_subjects(x)
    psi = mos.copy()
    delta = np.nanmean(over_stimuli(x - psi[:, None, None]), axis=0)
    converged = False
    it = 0
    while it < max_iter:
        it += 1
        prev = psi
        resid = x - psi[:, None, None] - delta[None, :, None]
        nu = np.maximum(np.nanstd(over_stimuli(resid), axis=0), min_inconsistency)
        w = np.broadcast_to((1.0 / (nu**2 + WEIGHT_EPSILON))[None, :, None], x.shape)
        s = x - delta[None, :, None]
        psi = np.nansum((s * w).reshape(n_j, -1), axis=1) / np.sum(
            np.where(seen, w, 0.0).reshape(n_j, -1), axis=1
        )
        delta = np.nanmean(over_stimuli(x - psi[:, None, None]), axis=0)
        if np.linalg.norm(prev - psi) < tol:
            converged = True
            break
    inv_var = np.where(seen, 1.0 / (nu**2)[None, :, None], 0.0)
    with np.errstate(divide="ignore"):
        quality_se = 1.0 / np.sqrt(inv_var.reshape(n_j, -1).sum(axis=1))
        bias_se = 1.0 / np.sqrt(over_stimuli(inv_var).sum(axis=0))
    mean_bias = float(np.mean(delta))
    return SubjectModel(
        stimuli=stimuli,
        subjects=subjects,
        quality=psi + mean_bias,
        quality_se=quality_se,
        bias=delta - mean_bias,
        bias_se=bias_se,
        inconsistency=nu,
        confidence=confidence,
        iterations=it,
        converged=converged,
        votes=int(seen.sum()),
        missing_votes=int((~seen).sum()),
        mos=mos,
    )


def vote_array(
    rows: pd.DataFrame, value: str, factors: list[str], subject: str
) -> tuple[np.ndarray, list[tuple], list[str]]:
    """(stimuli, subjects, repetitions) votes from long rows: a stimulus is a condition (one level of each factor),
    repetitions in trial order; NaN where a participant gave no vote. Returns (votes, conditions, subjects)."""
    d = rows.dropna(subset=[value])
    keys = [d[f].astype(str) for f in factors]
    cond = pd.Series(list(zip(*keys, strict=True)), index=d.index) if factors else pd.Series([()] * len(d))
    conditions = sorted(set(cond), key=lambda c: _level_key(rows, factors, c))
    subjects = [str(s) for s in pd.unique(rows[subject])]
    order = d.sort_values("trial") if "trial" in d.columns else d
    rep = order.groupby([order[subject].astype(str), cond.loc[order.index]], sort=False).cumcount()
    n_r = int(rep.max()) + 1 if len(rep) else 1
    x = np.full((len(conditions), len(subjects), n_r), np.nan)
    ci = {c: k for k, c in enumerate(conditions)}
    si = {s: k for k, s in enumerate(subjects)}
    for idx, r in rep.items():
        x[ci[cond.loc[idx]], si[str(order.at[idx, subject])], int(r)] = float(order.at[idx, value])
    return x, conditions, subjects


def _level_key(rows: pd.DataFrame, factors: list[str], c: tuple):
    out = []
    for f, lv in zip(factors, c, strict=True):
        col = rows[f]
        cats = [str(x) for x in col.cat.categories] if isinstance(col.dtype, pd.CategoricalDtype) else []
        out.append(cats.index(lv) if lv in cats else len(cats))
    return tuple(out)


def subject_model_table(model: SubjectModel, factors: list[str]) -> tuple[pd.DataFrame, pd.DataFrame]:
    """(per condition: levels, MOS, psi, its CI and se; per participant: bias, its se, inconsistency)."""
    lo, hi = model.quality_ci
    q = pd.DataFrame([dict(zip(factors, c, strict=True)) for c in model.stimuli])
    q["mos"] = model.mos
    q["quality"] = model.quality
    q["ci_low"] = lo
    q["ci_high"] = hi
    q["se"] = model.quality_se
    s = pd.DataFrame(
        {
            "participant": model.subjects,
            "bias": model.bias,
            "bias_se": model.bias_se,
            "inconsistency": model.inconsistency,
        }
    )
    return q, s
