"""The tidy long table of study data, its files (CSV, Parquet) and its validation.

One row per observation::

    participant  trial  phase     <factor columns...>  measure            value  time_ns
    P01          3      test      ground  A2           task_difficulty    2      1700000000000000000
    P01                 pre                            ssq.nausea         0

- ``participant``: id string; ``trial``: 1-based trial number from the plan (empty for questionnaires outside
  trials); ``phase``: "training" or "test" for trials, an SSQ phase name ("pre", "post") for SSQ answers;
- one column per factor, holding the level of that trial (empty on SSQ rows);
- ``measure``: a measure name from the study, or ``ssq.<item key>`` for an SSQ answer (0..3);
- ``value``: a number, or empty for a missing vote (a question left unanswered);
- ``time_ns``: optional integer capture time of the observation (ns);
- ``censored``: optional, 1 on a task metric whose event did not happen within the attempt: the value is then the
  time the attempt ran (a lower bound: "target not reached within 120 s" is ``value`` 120, ``censored`` 1);
  empty or 0 for an observed value.

Missing observations are allowed: an empty value, or no row for a measure in a trial. They are no fault of the
table; :func:`missing_observations` lists them and each analysis says how it treats them (docs/qoe.md). With
``complete=True`` :func:`validate` refuses them as before.

Validation gathers every fault and raises one QoEDataError whose issues each name the row and column
(rows count data rows from 1; in a CSV file row r is line r + 1).
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pandas as pd

from teleview.errors import UserError
from teleview.qoe.plan import Study
from teleview.qoe.questionnaires import SSQ_KEYS, SSQ_MEASURE_PREFIX

REQUIRED_COLUMNS = ("participant", "trial", "phase", "measure", "value")
OPTIONAL_COLUMNS = ("time_ns", "censored")
TRIAL_PHASES = ("training", "test")
ROW = "_row"  # internal column: 1-based data row number in the source file


@dataclass(frozen=True)
class DataIssue:
    kind: str  # "column", "type", "unknown_participant", "unknown_level", "unknown_measure", "off_scale", ...
    message: str
    row: int | None = None
    column: str | None = None
    participant: str | None = None


@dataclass
class QoEDataError(UserError, ValueError):
    source: str
    issues: list[DataIssue] = field(default_factory=list)

    def __str__(self) -> str:
        head = f"{self.source}: {len(self.issues)} problem(s) in the study data"
        lines = [f"  - {_where(i)}{i.message}" for i in self.issues[:30]]
        if len(self.issues) > 30:
            lines.append(f"  ... and {len(self.issues) - 30} more")
        return "\n".join([head, *lines])


def _where(issue: DataIssue) -> str:
    parts = []
    if issue.row is not None:
        parts.append(f"row {issue.row}")
    if issue.column is not None:
        parts.append(f"column {issue.column!r}")
    return (", ".join(parts) + ": ") if parts else ""


def read_table(path: str | Path) -> pd.DataFrame:
    """Read a long table from .csv or .parquet, keeping every cell as read (strings for CSV) plus ``_row``.

    Use :func:`validate` (or :func:`load_table`) to check and type it.
    """
    path = Path(path)
    if not path.exists():
        raise FileNotFoundError(f"{path}: study data file not found")
    suffix = path.suffix.lower()
    try:
        if suffix == ".csv":
            df = pd.read_csv(path, dtype=str, keep_default_na=False, encoding="utf-8-sig")
        elif suffix in (".parquet", ".pq"):
            df = pd.read_parquet(path)
        else:
            raise ValueError(f"{path}: unknown table format {suffix!r}; expected .csv or .parquet")
    except UnicodeDecodeError as exc:
        raise QoEDataError(
            str(path), [DataIssue("file", f"not UTF-8 text (byte {exc.start}); expected a CSV table")]
        ) from None
    except pd.errors.EmptyDataError:
        raise QoEDataError(
            str(path), [DataIssue("file", f"empty file; expected a header with {list(REQUIRED_COLUMNS)}")]
        ) from None
    except pd.errors.ParserError as exc:
        raise QoEDataError(str(path), [DataIssue("file", f"not a readable CSV table: {exc}")]) from None
    except ValueError as exc:  # pyarrow's ArrowInvalid for a damaged Parquet file
        if suffix in (".parquet", ".pq"):
            raise QoEDataError(
                str(path), [DataIssue("file", f"not a readable Parquet file: {exc}")]
            ) from None
        raise
    df[ROW] = np.arange(1, len(df) + 1)
    return df


def load_table(
    path: str | Path, study: Study | None = None, plan: pd.DataFrame | None = None, complete: bool = False
) -> pd.DataFrame:
    """Read and validate a study data file; raises QoEDataError listing every fault."""
    return validate(read_table(path), study=study, plan=plan, source=str(path), complete=complete)


def write_table(table: pd.DataFrame, path: str | Path) -> Path:
    """Write a long table as CSV or Parquet (chosen by the suffix); an existing file is replaced only by a whole
    one (written under a temporary name, renamed when complete)."""
    from teleview.files import replacing

    path = Path(path)
    out = table.drop(columns=[ROW], errors="ignore")
    suffix = path.suffix.lower()
    if suffix not in (".csv", ".parquet", ".pq"):
        raise ValueError(f"{path}: unknown table format; expected .csv or .parquet")
    with replacing(path) as tmp:
        if suffix == ".csv":
            out.to_csv(tmp, index=False)
        else:
            out.to_parquet(tmp, index=False)
    return path


def factor_columns(table: pd.DataFrame, study: Study | None = None) -> list[str]:
    """The factor columns: the study's factors, else every column that is not a standard column."""
    if study is not None:
        return list(study.factor_names)
    std = set(REQUIRED_COLUMNS) | set(OPTIONAL_COLUMNS) | {ROW, "block", "repetition"}
    return [c for c in table.columns if c not in std]


def _blank(v) -> bool:
    return (
        v is None
        or (isinstance(v, float) and np.isnan(v))
        or (isinstance(v, str) and v.strip() == "")
        or v is pd.NA
    )


def validate(
    table: pd.DataFrame,
    study: Study | None = None,
    plan: pd.DataFrame | None = None,
    source: str = "<table>",
    complete: bool = False,
) -> pd.DataFrame:
    """Check a long table and return it typed (value float, NaN for a missing vote; trial Int64; factors
    categorical in level order; ``censored`` bool when the table has that column).

    Faults (each a DataIssue naming row and column): missing column; value (other than empty on a trial row),
    trial or censored not a number; unknown participant (not in ``plan``); factor level not in the study, or not
    the plan's level for that trial; unknown measure; value off the measure's scale or range; censored on a rating
    or on an empty value; duplicate (participant, phase, trial, measure); incomplete SSQ. With ``complete``, also a
    missing vote (an empty value) and a missing cell (a participant without an observation of a measure in some
    condition).
    """
    issues: list[DataIssue] = []
    df = table.copy()
    if ROW not in df.columns:
        df[ROW] = np.arange(1, len(df) + 1)
    factors = factor_columns(df, study)
    missing_cols = [c for c in (*REQUIRED_COLUMNS, *factors) if c not in df.columns]
    for c in missing_cols:
        issues.append(
            DataIssue(
                "column", f"missing column (expected columns {[*REQUIRED_COLUMNS, *factors]})", column=c
            )
        )
    if missing_cols:
        raise QoEDataError(source, issues)
    if df.empty:
        raise QoEDataError(source, [DataIssue("rows", "no observations: the table has no data rows")])

    rows = df[ROW].to_numpy()
    part = df["participant"].astype("string").str.strip()
    measure = df["measure"].astype("string").str.strip()
    phase = df["phase"].astype("string").str.strip().fillna("")
    is_ssq = measure.str.startswith(SSQ_MEASURE_PREFIX).fillna(False).to_numpy()

    value = pd.to_numeric(df["value"], errors="coerce").to_numpy(dtype=float)
    raw_value = df["value"].to_numpy()
    blank_value = np.array([_blank(v) for v in raw_value], dtype=bool)
    for i in np.flatnonzero(~np.isfinite(value)):
        if blank_value[i] and not complete and not is_ssq[i]:
            continue  # a missing vote: allowed, counted by missing_observations
        what = "empty" if blank_value[i] else f"{raw_value[i]!r} is not a number"
        issues.append(DataIssue("type", f"value {what}", int(rows[i]), "value", _s(part.iloc[i])))
    censored = None
    if "censored" in df.columns:
        raw_c = df["censored"].astype("string").str.strip().fillna("")
        censored = raw_c.isin(["1", "1.0", "true", "True"]).to_numpy(dtype=bool)
        bad_c = ~raw_c.isin(["", "0", "0.0", "1", "1.0", "true", "True", "false", "False"]).to_numpy(
            dtype=bool
        )
        for i in np.flatnonzero(bad_c):
            issues.append(
                DataIssue(
                    "type",
                    f"censored {raw_c.iloc[i]!r}: expected 1 (the event did not happen within the attempt), "
                    "0 or empty",
                    int(rows[i]),
                    "censored",
                    _s(part.iloc[i]),
                )
            )
        for i in np.flatnonzero(censored & (is_ssq | blank_value)):
            what = "an SSQ answer" if is_ssq[i] else "an empty value"
            issues.append(
                DataIssue(
                    "censored",
                    f"censored on {what}: a censored row holds the time the attempt ran",
                    int(rows[i]),
                    "censored",
                    _s(part.iloc[i]),
                )
            )
    trial = pd.to_numeric(df["trial"], errors="coerce")
    raw_trial = df["trial"].to_numpy()
    tv = trial.to_numpy(dtype=float)
    blank_trial = np.array([_blank(v) for v in raw_trial], dtype=bool)
    good_trial = np.isfinite(tv) & (np.mod(np.nan_to_num(tv), 1) == 0) & (np.nan_to_num(tv) >= 1)
    for i in np.flatnonzero(~good_trial & ~(is_ssq & blank_trial)):
        what = "empty" if blank_trial[i] else f"{raw_trial[i]!r} is not a positive integer"
        issues.append(DataIssue("type", f"trial {what}", int(rows[i]), "trial", _s(part.iloc[i])))
    for i in np.flatnonzero(part.isna().to_numpy() | (part.fillna("") == "").to_numpy()):
        issues.append(DataIssue("type", "participant is empty", int(rows[i]), "participant"))
    for i in np.flatnonzero(measure.isna().to_numpy() | (measure.fillna("") == "").to_numpy()):
        issues.append(DataIssue("type", "measure is empty", int(rows[i]), "measure", _s(part.iloc[i])))

    time_ns = None
    if "time_ns" in df.columns:
        raw_t = df["time_ns"].astype("string").str.strip()
        raw_t = raw_t.mask(raw_t == "")
        time_ns = pd.to_numeric(raw_t, errors="coerce", dtype_backend="numpy_nullable")
        bad_t = (time_ns.isna() & raw_t.notna()).to_numpy(dtype=bool)
        if time_ns.dtype.kind == "f" or str(time_ns.dtype) == "Float64":
            bad_t |= (time_ns.notna() & (time_ns != time_ns.round())).fillna(False).to_numpy(dtype=bool)
        for i in np.flatnonzero(bad_t):
            issues.append(
                DataIssue(
                    "type",
                    f"time_ns {raw_t.iloc[i]!r} is not an integer (nanoseconds)",
                    int(rows[i]),
                    "time_ns",
                    _s(part.iloc[i]),
                )
            )
        if not bad_t.any():
            time_ns = time_ns.astype("Int64")

    # phases
    ssq_phases = set(study.ssq_phases) if study is not None and study.ssq_phases else None
    ph_arr = phase.to_numpy(dtype=object)
    bad_ph = ~is_ssq & ~np.isin(ph_arr, TRIAL_PHASES)
    for i in np.flatnonzero(bad_ph):
        issues.append(
            DataIssue(
                "unknown_phase",
                f"phase {ph_arr[i]!r} is not one of {list(TRIAL_PHASES)}",
                int(rows[i]),
                "phase",
                _s(part.iloc[i]),
            )
        )
    if ssq_phases is not None:
        for i in np.flatnonzero(is_ssq & ~np.isin(ph_arr, sorted(ssq_phases))):
            issues.append(
                DataIssue(
                    "unknown_phase",
                    f"SSQ phase {ph_arr[i]!r} is not one of {sorted(ssq_phases)}",
                    int(rows[i]),
                    "phase",
                    _s(part.iloc[i]),
                )
            )

    # participants against the plan
    plan_levels: dict[tuple[str, int], tuple[str, ...]] = {}
    if plan is not None:
        known = set(plan["participant"].astype(str))
        for i in np.flatnonzero(~part.isin(known).fillna(False).to_numpy() & part.notna().to_numpy()):
            if part.iloc[i] == "":
                continue
            issues.append(
                DataIssue(
                    "unknown_participant",
                    f"unknown participant {part.iloc[i]!r} (not in the plan)",
                    int(rows[i]),
                    "participant",
                    part.iloc[i],
                )
            )
        for rec in plan.itertuples(index=False):
            d = rec._asdict()
            plan_levels[(str(d["participant"]), int(d["trial"]))] = tuple(
                str(d[f]) for f in factors if f in d
            )

    # factor levels
    level_order: dict[str, list[str]] = {}
    for f in factors:
        col = df[f].astype("string").str.strip().fillna("")
        df[f] = col
        if study is not None:
            allowed = list(next(x.levels for x in study.factors if x.name == f))
            bad = np.flatnonzero(~is_ssq & ~col.isin(allowed).to_numpy())
            for i in bad:
                issues.append(
                    DataIssue(
                        "unknown_level",
                        f"level {col.iloc[i]!r} of factor {f!r} is not one of {allowed}",
                        int(rows[i]),
                        f,
                        _s(part.iloc[i]),
                    )
                )
            level_order[f] = allowed
        else:
            level_order[f] = [v for v in pd.unique(col[~is_ssq]) if v != ""]
            for i in np.flatnonzero(~is_ssq & (col == "").to_numpy()):
                issues.append(
                    DataIssue(
                        "unknown_level",
                        f"factor {f!r} is empty on a trial row",
                        int(rows[i]),
                        f,
                        _s(part.iloc[i]),
                    )
                )
    if plan_levels:
        planned_participants = {p for p, _ in plan_levels}
        part_arr = part.fillna("").to_numpy(dtype=object)
        tv_arr = trial.to_numpy(dtype=float)
        level_arr = [df[f].to_numpy(dtype=object) for f in factors]
        for i in np.flatnonzero(~is_ssq):
            if not np.isfinite(tv_arr[i]) or part_arr[i] not in planned_participants:
                continue
            key = (part_arr[i], int(tv_arr[i]))
            if key not in plan_levels:
                issues.append(
                    DataIssue(
                        "unknown_trial",
                        f"trial {key[1]} of {key[0]} is not in the plan",
                        int(rows[i]),
                        "trial",
                        key[0],
                    )
                )
                continue
            got = tuple(str(col[i]) for col in level_arr)
            if got != plan_levels[key]:
                issues.append(
                    DataIssue(
                        "plan_mismatch",
                        f"levels {got} differ from the plan's {plan_levels[key]} "
                        f"for trial {key[1]} of {key[0]}",
                        int(rows[i]),
                        factors[0],
                        key[0],
                    )
                )

    # measures and their ranges
    meas_arr = measure.fillna("").to_numpy(dtype=object)
    ssq_ok = np.isfinite(value) & (np.mod(np.nan_to_num(value), 1) == 0) & (value >= 0) & (value <= 3)
    if is_ssq.any():
        items = np.array([m[len(SSQ_MEASURE_PREFIX) :] for m in meas_arr[is_ssq]], dtype=object)
        for j in np.flatnonzero(~np.isin(items, SSQ_KEYS)):
            i = np.flatnonzero(is_ssq)[j]
            issues.append(
                DataIssue(
                    "unknown_measure",
                    f"unknown SSQ item {items[j]!r}; expected one of {list(SSQ_KEYS)}",
                    int(rows[i]),
                    "measure",
                    _s(part.iloc[i]),
                )
            )
        for i in np.flatnonzero(is_ssq & np.isfinite(value) & ~ssq_ok):
            issues.append(
                DataIssue(
                    "off_scale",
                    f"{meas_arr[i]} = {value[i]:g} is off the SSQ scale (0, 1, 2, 3)",
                    int(rows[i]),
                    "value",
                    _s(part.iloc[i]),
                )
            )
    if study is not None:
        by_name = {m.name: m for m in study.measures}
        for i in np.flatnonzero(~is_ssq & (meas_arr != "") & ~np.isin(meas_arr, list(by_name))):
            issues.append(
                DataIssue(
                    "unknown_measure",
                    f"unknown measure {meas_arr[i]!r}; the study defines {sorted(by_name)}",
                    int(rows[i]),
                    "measure",
                    _s(part.iloc[i]),
                )
            )
        if censored is not None:
            ratings = [n for n, m in by_name.items() if m.kind != "task"]
            for i in np.flatnonzero(censored & np.isin(meas_arr, ratings)):
                issues.append(
                    DataIssue(
                        "censored",
                        f'censored on rating {meas_arr[i]!r}: only task metrics (kind = "task") can be censored',
                        int(rows[i]),
                        "censored",
                        _s(part.iloc[i]),
                    )
                )
        for name, m in by_name.items():
            sel = np.flatnonzero(~is_ssq & (meas_arr == name) & np.isfinite(value))
            for i in sel[[not m.accepts(v) for v in value[sel]]] if sel.size else []:
                issues.append(
                    DataIssue(
                        "off_scale",
                        f"{name} = {value[i]:g} is off the scale: expected {m.expected()}",
                        int(rows[i]),
                        "value",
                        _s(part.iloc[i]),
                    )
                )

    # duplicates
    key_trial = trial.astype("Float64").astype("string").fillna("")
    dup_key = pd.DataFrame({"p": part.fillna(""), "ph": phase, "t": key_trial, "m": measure.fillna("")})
    dups = dup_key.duplicated(keep=False).to_numpy()
    if dups.any():
        first: dict[tuple, int] = {}
        for i in np.flatnonzero(dups):
            k = tuple(dup_key.iloc[i])
            if k in first:
                what = f"trial {k[2].removesuffix('.0')}" if k[2] else f"SSQ phase {k[1]!r}"
                issues.append(
                    DataIssue(
                        "duplicate",
                        f"duplicate: {k[3]} of {k[0]}, {what} already given on row {first[k]}",
                        int(rows[i]),
                        "trial",
                        k[0],
                    )
                )
            else:
                first[k] = int(rows[i])

    # missing cells (test trials: every participant x measure x condition observed at least once)
    test = (~is_ssq) & (phase == "test").to_numpy()
    if complete and factors and test.any():
        conds = list(pd.MultiIndex.from_product([level_order[f] for f in factors]))
        expected_measures = (
            [m.name for m in study.measures] if study is not None else list(pd.unique(measure[test].dropna()))
        )
        seen = set(zip(part[test], measure[test], *[df[f][test] for f in factors], strict=True))
        for p in [x for x in pd.unique(part[~is_ssq]) if isinstance(x, str) and x]:
            for m in expected_measures:
                for c in conds:
                    c = c if isinstance(c, tuple) else (c,)
                    if (p, m, *c) not in seen:
                        desc = ", ".join(f"{f}={lv}" for f, lv in zip(factors, c, strict=True))
                        issues.append(
                            DataIssue(
                                "missing_cell",
                                f"missing cell: no test observation of {m!r} for "
                                f"participant {p} in condition {desc}",
                                None,
                                "value",
                                p,
                            )
                        )
    # SSQ completeness
    if is_ssq.any():
        ssq = pd.DataFrame({"p": part[is_ssq], "ph": phase[is_ssq], "m": measure[is_ssq]})
        for (p, ph), g in ssq.groupby(["p", "ph"], sort=False):
            got = {m[len(SSQ_MEASURE_PREFIX) :] for m in g["m"]}
            lack = [k for k in SSQ_KEYS if k not in got]
            if lack:
                issues.append(
                    DataIssue(
                        "missing_cell", f"SSQ of {p} in phase {ph!r} lacks item(s) {lack}", None, "measure", p
                    )
                )
        if ssq_phases:
            for p in pd.unique(ssq["p"]):
                for ph in sorted(ssq_phases - set(ssq["ph"][ssq["p"] == p])):
                    issues.append(
                        DataIssue(
                            "missing_cell", f"no SSQ for participant {p} in phase {ph!r}", None, "phase", p
                        )
                    )
    if issues:
        raise QoEDataError(source, issues)

    out = pd.DataFrame(
        {
            "participant": part.astype(str).to_numpy(),
            "trial": trial.astype("Int64").array,
            "phase": phase.astype(str).to_numpy(),
        }
    )
    for f in factors:
        vals = df[f].to_numpy(dtype=object)
        out[f] = pd.Categorical(np.where(vals == "", None, vals), categories=level_order[f])
    out["measure"] = measure.astype(str).to_numpy()
    out["value"] = value
    if "time_ns" in df.columns:
        out["time_ns"] = time_ns.array
    if censored is not None:
        out["censored"] = censored
    out[ROW] = rows
    return out


def _s(v) -> str | None:
    return None if v is None or v is pd.NA else str(v)


def trial_rows(table: pd.DataFrame, phases: Sequence[str] = ("test",)) -> pd.DataFrame:
    """Rows of trial measures (not SSQ) in ``phases``."""
    is_ssq = table["measure"].astype(str).str.startswith(SSQ_MEASURE_PREFIX)
    return table[~is_ssq & table["phase"].isin(list(phases))]


def ssq_rows(table: pd.DataFrame) -> pd.DataFrame:
    return table[table["measure"].astype(str).str.startswith(SSQ_MEASURE_PREFIX)]


def missing_observations(
    table: pd.DataFrame, study: Study | None = None, plan: pd.DataFrame | None = None
) -> pd.DataFrame:
    """The observations a validated table lacks in its test trials: one row per (participant, measure, trial or
    condition) with ``reason`` "empty value" (the row is there, its value empty) or "no row".

    With a ``plan`` every planned test trial of each participant in the table is expected to hold every measure;
    without one, every participant is expected to have each measure at least once in every condition.
    Participants of the plan who are not in the table at all are not counted (they took no part).
    """
    factors = factor_columns(table, study)
    trials = trial_rows(table)
    measures = [m.name for m in study.measures] if study is not None else list(pd.unique(trials["measure"]))
    cols = ["participant", "trial", *factors, "measure", "reason"]
    out = []
    empty = trials[trials["value"].isna()]
    for r in empty.itertuples(index=False):
        d = r._asdict()
        out.append(
            {
                "participant": d["participant"],
                "trial": d["trial"],
                **{f: str(d[f]) for f in factors},
                "measure": d["measure"],
                "reason": "empty value",
            }
        )
    present = set(zip(trials["participant"], trials["measure"], strict=True))
    people = [p for p in pd.unique(table["participant"])]
    if plan is not None:
        pl = plan[plan["phase"].astype(str) == "test"] if "phase" in plan.columns else plan
        pl = pl[pl["participant"].astype(str).isin(people)]
        have = set(
            zip(
                trials["participant"],
                trials["trial"].astype("Int64").astype(float),
                trials["measure"],
                strict=True,
            )
        )
        for r in pl.itertuples(index=False):
            d = r._asdict()
            for m in measures:
                if (str(d["participant"]), float(d["trial"]), m) not in have:
                    out.append(
                        {
                            "participant": str(d["participant"]),
                            "trial": int(d["trial"]),
                            **{f: str(d[f]) for f in factors},
                            "measure": m,
                            "reason": "no row",
                        }
                    )
    elif factors:
        levels = [
            [str(x) for x in table[f].cat.categories]
            if isinstance(table[f].dtype, pd.CategoricalDtype)
            else [str(x) for x in pd.unique(trials[f])]
            for f in factors
        ]
        t = trials[trials["phase"] == "test"]
        have = set(zip(t["participant"], t["measure"], *[t[f].astype(str) for f in factors], strict=True))
        for p in people:
            if not any((p, m) in present for m in measures):
                continue  # SSQ only
            for m in measures:
                for c in pd.MultiIndex.from_product(levels):
                    c = c if isinstance(c, tuple) else (c,)
                    if (p, m, *c) not in have:
                        out.append(
                            {
                                "participant": p,
                                "trial": pd.NA,
                                **dict(zip(factors, c, strict=True)),
                                "measure": m,
                                "reason": "no row",
                            }
                        )
    return pd.DataFrame(out, columns=cols)
