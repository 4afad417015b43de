"""Synthetic study data for a plan: to try the tools, test the report, and size a study before running it.

Ratings come from a latent score per condition plus a participant offset (so observations are correlated within a
participant, as in a real within-subject study) and rating noise, rounded and clipped to the scale. Task
metrics are lognormal around a condition median. The default effects mimic the thesis's findings: the second
level of the first factor (the ground viewpoint) costs ``first_factor_drop`` scale units, and every level of the
second factor other than the first (the augmentations) recovers ``recovery`` of that loss.

Real studies are not complete, and the simulation can say so: a share ``failed_attempts`` of the attempts end at
the attempt limit without reaching the target (count metrics 0; the time metrics named in ``censored_measures``
recorded at ``attempt_limit_s`` with ``censored`` = 1; the other task metrics, undefined without a touch, not
written), and a share ``missing_votes`` of the rating answers are missing (half of them an empty value, half no
row at all).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import pandas as pd

from teleview.qoe.plan import Study
from teleview.qoe.questionnaires import SSQ_KEYS, SSQ_MEASURE_PREFIX


@dataclass(frozen=True)
class SimulationSettings:
    base_rating: float = 4.0
    first_factor_drop: float = 1.5  # scale units lost at the second level of the first factor
    recovery: float = 0.4  # share of that loss recovered at the other levels of the second factor
    participant_sd: float = 0.5
    noise_sd: float = 0.6
    seed: int = 0
    start_ns: int = 1_700_000_000_000_000_000
    trial_duration_ns: int = 90_000_000_000
    failed_attempts: float = 0.0  # share of attempts that end at the limit without reaching the target
    missing_votes: float = 0.0  # share of rating answers missing
    attempt_limit_s: float = 120.0
    censored_measures: tuple[str, ...] = ("time_to_target_s",)

    def __post_init__(self):
        for name in ("failed_attempts", "missing_votes"):
            v = getattr(self, name)
            if not 0.0 <= v <= 1.0:
                raise ValueError(f"{name} must be a share from 0 to 1, got {v}")
        if not self.attempt_limit_s > 0:
            raise ValueError(f"attempt_limit_s must be > 0 seconds, got {self.attempt_limit_s}")


def _condition_effect(study: Study, levels: dict[str, str], s: SimulationSettings) -> float:
    """Latent quality change of a condition, in scale units (negative = worse)."""
    f = study.factors
    drop = 0.0
    if f and levels[f[0].name] != f[0].levels[0]:
        drop = -s.first_factor_drop
        if len(f) > 1 and levels[f[1].name] != f[1].levels[0]:
            drop *= 1.0 - s.recovery
    return drop


def simulate(study: Study, plan: pd.DataFrame, settings: SimulationSettings | None = None) -> pd.DataFrame:
    """A long table (see teleview.qoe.data) of simulated observations for every trial in ``plan``, plus SSQs."""
    s = settings or SimulationSettings()
    rng = np.random.default_rng(s.seed)
    names = study.factor_names
    participants = list(pd.unique(plan["participant"]))
    offset = {p: rng.normal(0, s.participant_sd) for p in participants}
    skill = {p: rng.normal(0, 0.2) for p in participants}
    rows = []
    any_censored = False
    for rec in plan.itertuples(index=False):
        d = rec._asdict()
        levels = {n: d[n] for n in names}
        eff = _condition_effect(study, levels, s)
        failed = s.failed_attempts > 0 and rng.random() < s.failed_attempts
        t_ns = (
            s.start_ns + participants.index(d["participant"]) * 10**13 + int(d["trial"]) * s.trial_duration_ns
        )
        for m in study.measures:
            censored = False
            if m.kind == "rating":
                sc = m.scale
                latent = s.base_rating + eff + offset[d["participant"]] + rng.normal(0, s.noise_sd)
                v = float(np.clip(np.rint(latent), sc.low, sc.high))
                if s.missing_votes > 0 and rng.random() < s.missing_votes:
                    if rng.random() < 0.5:
                        continue  # no row
                    v = float("nan")  # an empty value
            elif failed:
                if m.unit == "count":
                    v = 0.0
                elif m.name in s.censored_measures:
                    v, censored = float(s.attempt_limit_s), True
                else:
                    continue  # undefined without a touch: not written
            else:
                hib = m.higher_is_better
                factor = np.exp(
                    (eff / 2.0) * (1 if hib else -1) + skill[d["participant"]] * (1 if hib else -1)
                )
                if m.unit == "count":
                    v = float(rng.poisson(4.0 * factor))
                else:
                    v = float(10.0 * factor * rng.lognormal(0, 0.25))
                if m.min is not None:
                    v = max(v, m.min)
                if m.max is not None:
                    v = min(v, m.max)
                if m.name in s.censored_measures and v >= s.attempt_limit_s:
                    v, censored = float(s.attempt_limit_s), True
            any_censored |= censored
            rows.append(
                {
                    "participant": d["participant"],
                    "trial": int(d["trial"]),
                    "phase": d["phase"],
                    **levels,
                    "measure": m.name,
                    "value": v,
                    "time_ns": t_ns,
                    "censored": int(censored),
                }
            )
    for p in participants:
        for k, ph in enumerate(study.ssq_phases):
            lam = 0.08 + 0.12 * k  # symptoms rise a little after the exposure
            for item in SSQ_KEYS:
                v = float(min(3, rng.poisson(lam)))
                rows.append(
                    {
                        "participant": p,
                        "trial": pd.NA,
                        "phase": ph,
                        **{n: "" for n in names},
                        "measure": SSQ_MEASURE_PREFIX + item,
                        "value": v,
                        "time_ns": pd.NA,
                        "censored": 0,
                    }
                )
    cols = ["participant", "trial", "phase", *names, "measure", "value", "time_ns"]
    out = pd.DataFrame(rows, columns=[*cols, "censored"])
    if not any_censored:
        out = out[cols]
    out["trial"] = out["trial"].astype("Int64")
    out["time_ns"] = out["time_ns"].astype("Int64")
    return out
