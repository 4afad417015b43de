"""The whole analysis of a validated study table: per measure MOS with CI, normality, repeated-measures ANOVA,
paired t-tests and subject screening; the SSQ scores and their pre/post comparison.

Only test-phase trials enter the statistics (training trials are practice). The unit of analysis is the
participant: repeated observations of one condition are averaged per participant first.

Missing observations (an empty value or no row), per analysis (every count is reported in ``missing``):

- MOS, its CI and Shapiro-Wilk per condition: every participant with a value in that condition (n per row);
- repeated-measures ANOVA and paired t-tests: participants with a value in every condition (listwise), the
  others named in ``anova_note``;
- the subject model (ratings): every vote there is (maximum likelihood leaves a missing vote out of its sums).

Censored task metrics (``censored`` = 1: the target was not reached, the value is the time the attempt ran) enter
MOS and ANOVA at that time, a lower bound, so those understate the true time; the note says how many, and
``censoring`` gives per condition the Kaplan-Meier median time with its CI and the restricted mean up to the
attempt limit, which treat them as censored (attempts pooled over participants).
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass, field

import numpy as np
import pandas as pd
from scipy import stats as sps

from teleview.qoe.anova import RMAnovaResult, rm_anova
from teleview.qoe.data import factor_columns, ssq_rows, trial_rows
from teleview.qoe.plan import Measure, Study
from teleview.qoe.questionnaires import SSQ_MEASURE_PREFIX, score_ssq
from teleview.qoe.screening import screen_subjects
from teleview.qoe.stats import mean_ci, mos_table, pairwise_paired, shapiro_table
from teleview.qoe.subject_model import (
    ROUNDING_SD,
    SubjectModel,
    fit_subject_model,
    subject_model_table,
    vote_array,
)

SUBJECT = "participant"
SSQ_SUBSCALES = ("nausea", "oculomotor", "disorientation", "total")


@dataclass
class MeasureAnalysis:
    measure: str
    kind: str
    unit: str
    n_participants: int
    mos: pd.DataFrame
    shapiro: pd.DataFrame
    pairwise: pd.DataFrame
    anova: RMAnovaResult | None = None
    anova_note: str = ""
    screening: pd.DataFrame | None = None
    spec: Measure | None = None
    order_effect: dict | None = None  # Spearman rho of value against test-trial position
    #: counts of what is missing: empty_values, missing_cells (participant x condition without a value),
    #: complete_participants (every condition), participants
    missing: dict = field(default_factory=dict)
    subject_model: SubjectModel | None = None
    subject_quality: pd.DataFrame | None = None  # per condition: MOS, psi with CI (P.913 subject model)
    subject_bias: pd.DataFrame | None = None  # per participant: bias, its se, inconsistency
    subject_note: str = ""
    censoring: pd.DataFrame | None = None  # per condition: attempts, not reached, Kaplan-Meier median and CI
    notes: list[str] = field(default_factory=list)


@dataclass
class SSQAnalysis:
    scores: pd.DataFrame  # participant, phase, nausea, oculomotor, disorientation, total
    summary: pd.DataFrame  # phase, subscale, mean, ci_low, ci_high, sd, n
    comparison: pd.DataFrame  # subscale, phase_a, phase_b, mean_diff, t, p, wilcoxon_W, wilcoxon_p, n


@dataclass
class StudyAnalysis:
    name: str
    factors: list[str]
    levels: dict[str, list[str]]
    measures: list[MeasureAnalysis] = field(default_factory=list)
    ssq: SSQAnalysis | None = None
    n_participants: int = 0
    confidence: float = 0.95

    def measure(self, name: str) -> MeasureAnalysis:
        for m in self.measures:
            if m.measure == name:
                return m
        raise KeyError(name)


def analyse(
    table: pd.DataFrame,
    study: Study | None = None,
    confidence: float = 0.95,
    ci_method: str = "t",
    screen: bool = True,
) -> StudyAnalysis:
    """Analyse a table returned by :func:`teleview.qoe.data.validate`."""
    factors = factor_columns(table, study)
    trials = trial_rows(table)
    levels = {
        f: [
            str(x)
            for x in (
                table[f].cat.categories
                if isinstance(table[f].dtype, pd.CategoricalDtype)
                else pd.unique(trials[f])
            )
        ]
        for f in factors
    }
    names = [m.name for m in study.measures] if study is not None else list(pd.unique(trials["measure"]))
    result = StudyAnalysis(
        name=study.name if study is not None else "QoE study",
        factors=factors,
        levels=levels,
        n_participants=int(table[SUBJECT].nunique()),
        confidence=confidence,
    )
    for name in names:
        d_all = trials[trials["measure"] == name]
        d = d_all.dropna(subset=["value"])
        if d.empty:
            continue
        spec = study.measure(name) if study is not None else None
        missing, complete = _missing_counts(d_all, d, factors, levels)
        d_complete = d[d[SUBJECT].isin(complete)]
        ma = MeasureAnalysis(
            measure=name,
            kind=spec.kind if spec else "rating",
            unit=spec.unit if spec else "",
            n_participants=int(d[SUBJECT].nunique()),
            mos=mos_table(d, "value", factors, SUBJECT, confidence, ci_method),
            shapiro=shapiro_table(d, "value", factors, SUBJECT),
            pairwise=pairwise_paired(d_complete, "value", factors[:2], SUBJECT)
            if 1 <= len(factors) <= 2 and d_complete[SUBJECT].nunique() >= 2
            else pd.DataFrame(),
            spec=spec,
            missing=missing,
        )
        if missing["empty_values"] or missing["missing_cells"]:
            ma.notes.append(
                f"missing: {missing['empty_values']} empty value(s), {missing['missing_cells']} participant x "
                f"condition cell(s) without a value; MOS per condition over the participants with a value there, "
                f"ANOVA and paired t-tests over the {missing['complete_participants']} of "
                f"{missing['participants']} participants with every condition"
            )
        if "censored" in d.columns and bool(d["censored"].any()):
            ma.censoring = censoring_table(d, factors, confidence)
            k = int(d["censored"].sum())
            ma.notes.append(
                f"{k} of {len(d)} attempts did not reach the target (censored: the value is the time the attempt "
                "ran); MOS and ANOVA take that time, a lower bound, so they understate the time; the Kaplan-Meier "
                "table treats them as censored"
            )
        if ma.kind == "rating" and factors:
            try:
                votes, conds, subs = vote_array(d, "value", factors, SUBJECT)
                ma.subject_model = fit_subject_model(
                    votes, conds, subs, confidence=confidence, min_inconsistency=ROUNDING_SD
                )
                ma.subject_quality, ma.subject_bias = subject_model_table(ma.subject_model, factors)
                ma.subject_quality = _sort_like(ma.subject_quality, ma.mos, factors)
            except ValueError as exc:
                ma.subject_note = f"no subject model: {exc}"
        try:
            ma.anova = rm_anova(d, "value", factors, SUBJECT)
            notes = []
            if ma.anova.dropped_subjects:
                notes.append(
                    f"participants without every cell left out: {', '.join(ma.anova.dropped_subjects)}"
                )
            notes += [f"{e.source}: {e.sphericity.note}" for e in ma.anova.effects if e.sphericity.note]
            ma.anova_note = "; ".join(notes)
        except ValueError as exc:
            ma.anova_note = f"no ANOVA: {exc}"
        if screen and (spec is None or spec.kind == "rating"):
            ma.screening = screen_subjects(d, "value", factors, SUBJECT)
        ma.order_effect = order_effect(d)
        result.measures.append(ma)
    ssq = ssq_rows(table)
    if not ssq.empty:
        result.ssq = analyse_ssq(ssq, study.ssq_phases if study is not None else None, confidence)
    return result


def _missing_counts(
    d_all: pd.DataFrame, d: pd.DataFrame, factors: list[str], levels: dict
) -> tuple[dict, list]:
    """Counts of missing values of one measure and the participants with a value in every condition."""
    people = [str(p) for p in pd.unique(d_all[SUBJECT])]
    n_cond = int(np.prod([len(levels[f]) for f in factors])) if factors else 1
    if factors:
        cells = d.groupby([SUBJECT, *factors], observed=True).size()
        per = cells.groupby(level=0).size().reindex(people, fill_value=0)
    else:
        per = d.groupby(SUBJECT).size().clip(upper=1).reindex(people, fill_value=0)
    complete = [p for p in people if per[p] == n_cond]
    return {
        "empty_values": int(d_all["value"].isna().sum()),
        "missing_cells": int(n_cond * len(people) - per.sum()),
        "complete_participants": len(complete),
        "participants": len(people),
    }, complete


def _sort_like(table: pd.DataFrame, mos: pd.DataFrame, factors: list[str]) -> pd.DataFrame:
    key = [tuple(str(r[f]) for f in factors) for _, r in mos.iterrows()]
    pos = {k: i for i, k in enumerate(key)}
    order = sorted(
        range(len(table)), key=lambda i: pos.get(tuple(str(table.iloc[i][f]) for f in factors), 1e9)
    )
    return table.iloc[order].reset_index(drop=True)


def kaplan_meier(times, censored, confidence: float = 0.95) -> dict:
    """Kaplan-Meier summary of right-censored times: median with its CI (where the survival curve and its
    Greenwood band cross 0.5; inf when they never do) and the restricted mean up to the largest time."""
    from scipy.stats import CensoredData, ecdf

    t = np.asarray(times, dtype=float)
    c = np.asarray(censored, dtype=bool)
    res = ecdf(CensoredData(uncensored=t[~c], right=t[c]))
    sf = res.sf
    q, p = sf.quantiles, sf.probabilities

    def crossing(prob):
        below = np.flatnonzero(prob <= 0.5)
        return float(q[below[0]]) if below.size else float("inf")

    with (
        warnings.catch_warnings()
    ):  # Greenwood's band is undefined where the curve reaches 0: NaN, as it should
        warnings.simplefilter("ignore", RuntimeWarning)
        ci = sf.confidence_interval(confidence)
    grid = np.concatenate([[0.0], q])
    surv = np.concatenate([[1.0], p])
    rmean = float(np.sum(np.diff(grid) * surv[:-1]))
    return {
        "median": crossing(p),
        "median_ci_low": crossing(ci.low.probabilities),
        "median_ci_high": crossing(ci.high.probabilities),
        "restricted_mean": rmean,
        "restricted_to": float(t.max()) if t.size else float("nan"),
    }


def censoring_table(d: pd.DataFrame, factors: list[str], confidence: float = 0.95) -> pd.DataFrame:
    """Per condition: attempts, how many did not reach the target, and the Kaplan-Meier summary of the time."""
    rows = []
    groups = d.groupby(factors, observed=True, sort=True) if factors else [((), d)]
    for key, g in groups:
        key = key if isinstance(key, tuple) else (key,)
        km = kaplan_meier(g["value"], g["censored"], confidence)
        rows.append(
            {
                **dict(zip(factors, [str(k) for k in key], strict=True)),
                "attempts": len(g),
                "not_reached": int(g["censored"].sum()),
                "km_median": km["median"],
                "ci_low": km["median_ci_low"],
                "ci_high": km["median_ci_high"],
                "restricted_mean": km["restricted_mean"],
            }
        )
    return pd.DataFrame(rows)


def order_effect(rows: pd.DataFrame) -> dict | None:
    """Does the presentation order matter? Spearman rho between each observation's test-trial position (1 = first
    test trial of its participant) and its value, pooled over participants (the thesis found none)."""
    d = rows.dropna(subset=["trial", "value"])
    if d.empty:
        return None
    pos = d.groupby(SUBJECT, sort=False)["trial"].rank(method="dense").to_numpy(dtype=float)
    v = d["value"].to_numpy(dtype=float)
    if np.ptp(pos) == 0 or np.ptp(v) == 0:
        return None
    r = sps.spearmanr(pos, v)
    return {"rho": float(r.statistic), "p": float(r.pvalue), "n": int(v.size)}


def analyse_ssq(rows: pd.DataFrame, phases=None, confidence: float = 0.95) -> SSQAnalysis:
    """Score each participant's SSQ per phase and compare consecutive phases (paired t and Wilcoxon)."""
    phases = list(phases) if phases else list(pd.unique(rows["phase"]))
    recs = []
    for (p, ph), g in rows.groupby([SUBJECT, "phase"], sort=False):
        answers = {m[len(SSQ_MEASURE_PREFIX) :]: v for m, v in zip(g["measure"], g["value"], strict=True)}
        s = score_ssq(answers)
        recs.append(
            {
                SUBJECT: p,
                "phase": ph,
                "nausea": s.nausea,
                "oculomotor": s.oculomotor,
                "disorientation": s.disorientation,
                "total": s.total,
            }
        )
    scores = pd.DataFrame(recs)
    summ = []
    for ph in phases:
        part = scores[scores["phase"] == ph]
        for sub in SSQ_SUBSCALES:
            ci = mean_ci(part[sub].to_numpy(), confidence)
            summ.append(
                {
                    "phase": ph,
                    "subscale": sub,
                    "mean": ci.mean,
                    "ci_low": ci.low,
                    "ci_high": ci.high,
                    "sd": ci.sd,
                    "n": ci.n,
                }
            )
    comp = []
    for a, b in zip(phases[:-1], phases[1:], strict=True):
        wa = scores[scores["phase"] == a].set_index(SUBJECT)
        wb = scores[scores["phase"] == b].set_index(SUBJECT)
        both = wa.index.intersection(wb.index)
        for sub in SSQ_SUBSCALES:
            x = wb.loc[both, sub].to_numpy(dtype=float)
            y = wa.loc[both, sub].to_numpy(dtype=float)
            diff = x - y
            if both.size >= 2 and np.ptp(diff) > 0:
                t = sps.ttest_rel(x, y)
                tval, tp = float(t.statistic), float(t.pvalue)
            else:
                tval, tp = float("nan"), float("nan")
            if np.any(diff != 0):
                ties = np.unique(np.abs(diff[diff != 0])).size < np.count_nonzero(diff)
                exact_ok = diff.size <= 25 and not ties and np.all(diff != 0)
                w = sps.wilcoxon(x, y, method="exact" if exact_ok else "approx")
                wv, wp = float(w.statistic), float(w.pvalue)
            else:
                wv, wp = float("nan"), float("nan")
            comp.append(
                {
                    "subscale": sub,
                    "phase_a": a,
                    "phase_b": b,
                    "mean_diff": float(diff.mean()) if diff.size else float("nan"),
                    "t": tval,
                    "p": tp,
                    "wilcoxon_W": wv,
                    "wilcoxon_p": wp,
                    "n": int(both.size),
                }
            )
    return SSQAnalysis(scores, pd.DataFrame(summ), pd.DataFrame(comp))


def to_jsonable(a: StudyAnalysis) -> dict:
    """Plain dict (JSON-ready) of the analysis."""

    def records(df: pd.DataFrame | None):
        if df is None:
            return None
        return [{k: _py(v) for k, v in r.items()} for r in df.to_dict(orient="records")]

    out = {
        "name": a.name,
        "factors": a.factors,
        "levels": a.levels,
        "n_participants": a.n_participants,
        "confidence": a.confidence,
        "measures": [],
    }
    for m in a.measures:
        out["measures"].append(
            {
                "measure": m.measure,
                "kind": m.kind,
                "unit": m.unit,
                "n_participants": m.n_participants,
                "mos": records(m.mos),
                "shapiro": records(m.shapiro),
                "pairwise": records(m.pairwise),
                "anova": records(m.anova.table()) if m.anova else None,
                "anova_note": m.anova_note,
                "screening": records(m.screening),
                "order_effect": m.order_effect,
                "missing": m.missing,
                "subject_model": None
                if m.subject_model is None
                else {
                    "quality": records(m.subject_quality),
                    "subjects": records(m.subject_bias),
                    "iterations": m.subject_model.iterations,
                    "converged": m.subject_model.converged,
                    "votes": m.subject_model.votes,
                    "missing_votes": m.subject_model.missing_votes,
                    "max_mos_difference": m.subject_model.max_mos_difference,
                },
                "subject_note": m.subject_note,
                "censoring": records(m.censoring),
                "notes": m.notes,
            }
        )
    if a.ssq is not None:
        out["ssq"] = {
            "scores": records(a.ssq.scores),
            "summary": records(a.ssq.summary),
            "comparison": records(a.ssq.comparison),
        }
    return out


def _py(v):
    if isinstance(v, np.generic):
        v = v.item()
    if isinstance(v, float) and not np.isfinite(v):
        return None
    if v is pd.NA:
        return None
    return v
