"""Repeated-measures ANOVA (one or more within-subject factors) with sphericity tests and corrections.

Each effect is computed in the multivariate form: the cell means of every subject are projected on the effect's
orthonormal contrasts ``C`` (Kronecker products of per-factor orthonormal contrasts, averaging vectors for the
factors not in the effect). With ``T = Y C`` (subjects x df_effect):

- SS_effect = n * |mean(T)|^2, SS_error = sum of squared deviations of T from its column means (the univariate
  sums of squares, so F matches statsmodels' AnovaRM);
- Mauchly's W = det(S) / (tr(S)/p)^p with S = cov(T), chi2 = -(n-1)(1 - (2p^2+p+2)/(6p(n-1))) ln W,
  dof = p(p+1)/2 - 1 (Mauchly 1940), p-value with the second-order term of R's mauchly.test;
- Greenhouse-Geisser epsilon = tr(S)^2 / (p tr(S^2)) (Greenhouse & Geisser 1959; Box 1954);
- Huynh-Feldt epsilon = (n p eps_GG - 2) / (p (n - 1 - p eps_GG)), capped at 1 (Huynh & Feldt 1976);
- partial eta^2 = SS_effect / (SS_effect + SS_error); generalised eta^2 (Olejnik & Algina 2003, all factors
  manipulated within subjects) = SS_effect / (SS_effect + SS_subjects + all error SS).

scipy and statsmodels give F but not the sphericity test or the epsilons; those are written here.
"""

from __future__ import annotations

import itertools
from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
import pandas as pd
from scipy import stats


@dataclass(frozen=True)
class Sphericity:
    """Mauchly's test of sphericity for one effect (W = 1, p = 1 when the effect has one degree of freedom).

    With fewer participants than the effect has degrees of freedom plus one (n - 1 < p), the covariance of the
    contrasts is singular and the test is undefined: W, chi2 and p are NaN and ``note`` says why."""

    w: float
    chi2: float
    dof: int
    p: float
    note: str = ""

    @property
    def holds(self) -> bool | None:
        """True when the test does not reject sphericity at 5 %, None when the test is undefined."""
        return None if np.isnan(self.p) else bool(self.p >= 0.05)


@dataclass(frozen=True)
class AnovaEffect:
    source: str
    ss: float
    df: int
    ss_error: float
    df_error: int
    f: float
    p: float
    np2: float
    ng2: float
    eps_gg: float
    eps_hf: float
    p_gg: float
    p_hf: float
    sphericity: Sphericity

    @property
    def ms(self) -> float:
        return self.ss / self.df

    @property
    def ms_error(self) -> float:
        return self.ss_error / self.df_error


@dataclass(frozen=True)
class RMAnovaResult:
    dv: str
    within: tuple[str, ...]
    subject: str
    n_subjects: int
    dropped_subjects: tuple[str, ...]
    levels: tuple[tuple[str, ...], ...]
    effects: tuple[AnovaEffect, ...]
    ss_subjects: float

    def effect(self, source: str) -> AnovaEffect:
        for e in self.effects:
            if e.source == source:
                return e
        raise KeyError(f"no effect {source!r}; effects are {[e.source for e in self.effects]}")

    def table(self) -> pd.DataFrame:
        rows = []
        for e in self.effects:
            rows.append(
                {
                    "source": e.source,
                    "SS": e.ss,
                    "df": e.df,
                    "MS": e.ms,
                    "df_error": e.df_error,
                    "F": e.f,
                    "p": e.p,
                    "p_GG": e.p_gg,
                    "p_HF": e.p_hf,
                    "eps_GG": e.eps_gg,
                    "eps_HF": e.eps_hf,
                    "mauchly_W": e.sphericity.w,
                    "mauchly_p": e.sphericity.p,
                    "np2": e.np2,
                    "ng2": e.ng2,
                }
            )
        return pd.DataFrame(rows)


def orthonormal_contrasts(k: int) -> np.ndarray:
    """(k, k-1) orthonormal contrasts (columns orthogonal to the ones vector): normalised Helmert."""
    if k < 2:
        raise ValueError(f"a within factor needs at least 2 levels, got {k}")
    c = np.zeros((k, k - 1))
    for j in range(1, k):
        c[:j, j - 1] = 1.0
        c[j, j - 1] = -float(j)
        c[:, j - 1] /= np.linalg.norm(c[:, j - 1])
    return c


def mauchly(t_scores: np.ndarray, k: int | None = None) -> Sphericity:
    """Mauchly's sphericity test on orthonormally transformed scores (n subjects x p contrasts).

    ``k`` is the number of repeated-measures cells the contrasts come from (default p + 1). The p-value uses
    the chi-square approximation with its second-order term, as R's ``stats::mauchly.test`` does:
    rho = 1 - (2p^2 + p + 2) / (6 p (n-1)), z = -(n-1) rho ln W,
    w2 = (p+2)(p-1)(p-2)(2p^3 + 6p^2 + 3k + 2) / (288 ((n-1) p rho)^2),
    P = P1 + w2 (P2 - P1), with P1, P2 the chi-square tails of z on f and f + 4 degrees of freedom.
    """
    n, p = t_scores.shape
    if p < 2:
        return Sphericity(1.0, 0.0, 0, 1.0)
    k = p + 1 if k is None else k
    dof = p * (p + 1) // 2 - 1
    if n - 1 < p:
        return Sphericity(
            float("nan"),
            float("nan"),
            dof,
            float("nan"),
            f"Mauchly's test undefined: {n} participants for an effect with {p} degrees of freedom "
            f"(it needs at least {p + 1} participants); W and p are not reported",
        )
    s = np.cov(t_scores, rowvar=False)
    tr = np.trace(s)
    sign, logdet = np.linalg.slogdet(s)
    log_w = logdet - p * np.log(tr / p) if sign > 0 else -np.inf
    w = float(np.exp(log_w))
    df_resid = n - 1
    rho = 1.0 - (2 * p * p + p + 2) / (6.0 * p * df_resid)
    chi2 = float(-df_resid * rho * log_w)
    w2 = (p + 2) * (p - 1) * (p - 2) * (2 * p**3 + 6 * p**2 + 3 * k + 2) / (288.0 * (df_resid * p * rho) ** 2)
    p1 = stats.chi2.sf(chi2, dof)
    p2 = stats.chi2.sf(chi2, dof + 4)
    return Sphericity(w, chi2, dof, float(p1 + w2 * (p2 - p1)))


def epsilon_gg(t_scores: np.ndarray) -> float:
    """Greenhouse-Geisser epsilon from orthonormally transformed scores (n x p)."""
    p = t_scores.shape[1]
    if p < 2:
        return 1.0
    s = np.cov(t_scores, rowvar=False)
    return float(np.trace(s) ** 2 / (p * np.trace(s @ s)))


def epsilon_hf(eps_gg: float, n: int, p: int) -> float:
    """Huynh-Feldt epsilon for ``n`` subjects and an effect with ``p`` degrees of freedom (capped at 1)."""
    if p < 2:
        return 1.0
    return float(min(1.0, (n * p * eps_gg - 2.0) / (p * (n - 1 - p * eps_gg))))


def cell_array(
    data: pd.DataFrame, dv: str, within: Sequence[str], subject: str
) -> tuple[np.ndarray, list[str], list[list[str]], list[str]]:
    """Subject x cell means as an array (n, L1, L2, ...), with listwise deletion of incomplete subjects.

    Several observations in one cell are averaged. Returns (array, subjects kept, levels per factor, dropped).
    """
    for col in (dv, subject, *within):
        if col not in data.columns:
            raise KeyError(f"column {col!r} not in the data (columns: {list(data.columns)})")
    d = data[[subject, *within, dv]].dropna(subset=[dv])
    levels = [_levels(data[f]) for f in within]
    means = d.groupby([subject, *within], observed=True, sort=False)[dv].mean()
    full_index = pd.MultiIndex.from_product([_levels(data[subject]), *levels], names=[subject, *within])
    wide = means.reindex(full_index).unstack(list(within))
    complete = wide.notna().all(axis=1)
    dropped = [str(s) for s in wide.index[~complete]]
    wide = wide[complete]
    cols = pd.MultiIndex.from_product(levels, names=list(within)) if len(within) > 1 else levels[0]
    wide = wide.reindex(columns=cols)
    arr = wide.to_numpy(dtype=float).reshape((len(wide), *[len(lv) for lv in levels]))
    return arr, [str(s) for s in wide.index], [[str(x) for x in lv] for lv in levels], dropped


def _levels(col: pd.Series) -> list:
    if isinstance(col.dtype, pd.CategoricalDtype):
        return [c for c in col.cat.categories if (col == c).any()]
    return list(pd.unique(col.dropna()))


def rm_anova(data: pd.DataFrame, dv: str, within: str | Sequence[str], subject: str) -> RMAnovaResult:
    """Repeated-measures ANOVA of ``dv`` over one or more within factors on a long table.

    Level order follows a categorical column's categories, otherwise the order of first appearance.
    Subjects lacking a cell are dropped (listwise deletion) and listed in ``dropped_subjects``.
    """
    within = (within,) if isinstance(within, str) else tuple(within)
    arr, subjects, levels, dropped = cell_array(data, dv, within, subject)
    n = arr.shape[0]
    if n < 3:
        raise ValueError(f"repeated-measures ANOVA of {dv!r} needs at least 3 complete subjects, got {n}")
    k = len(within)
    sizes = arr.shape[1:]
    y = arr.reshape(n, -1)
    grand = y.mean()
    ss_subjects = float(y.shape[1] * ((y.mean(axis=1) - grand) ** 2).sum())

    contrasts = [orthonormal_contrasts(L) for L in sizes]
    averages = [np.full((L, 1), 1.0 / np.sqrt(L)) for L in sizes]
    raw = []
    for order in range(1, k + 1):
        for combo in itertools.combinations(range(k), order):
            c = np.ones((1, 1))
            for i in range(k):
                c = np.kron(c, contrasts[i] if i in combo else averages[i])
            t = y @ c
            p = t.shape[1]
            mean_t = t.mean(axis=0)
            ss = float(n * (mean_t**2).sum())
            ss_err = float(((t - mean_t) ** 2).sum())
            raw.append((" * ".join(within[i] for i in combo), t, p, ss, ss_err))
    ss_error_all = sum(r[4] for r in raw)
    effects = []
    for source, t, p, ss, ss_err in raw:
        df_err = p * (n - 1)
        f = (ss / p) / (ss_err / df_err) if ss_err > 0 else float("inf")
        gg = epsilon_gg(t)
        hf = epsilon_hf(gg, n, p)
        effects.append(
            AnovaEffect(
                source=source,
                ss=ss,
                df=p,
                ss_error=ss_err,
                df_error=df_err,
                f=float(f),
                p=float(stats.f.sf(f, p, df_err)),
                np2=ss / (ss + ss_err),
                ng2=ss / (ss + ss_subjects + ss_error_all),
                eps_gg=gg,
                eps_hf=hf,
                p_gg=float(stats.f.sf(f, p * gg, df_err * gg)),
                p_hf=float(stats.f.sf(f, p * hf, df_err * hf)),
                sphericity=mauchly(t, k=y.shape[1]),
            )
        )
    return RMAnovaResult(
        dv=dv,
        within=within,
        subject=subject,
        n_subjects=n,
        dropped_subjects=tuple(dropped),
        levels=tuple(tuple(lv) for lv in levels),
        effects=tuple(effects),
        ss_subjects=ss_subjects,
    )
