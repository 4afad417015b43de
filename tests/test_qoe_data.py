"""The long table: CSV/Parquet round trip, and one test per kind of fault, each error naming row and column."""

from __future__ import annotations

from pathlib import Path

import pandas as pd
import pytest

from teleview.qoe.data import (
    QoEDataError,
    load_table,
    missing_observations,
    read_table,
    validate,
    write_table,
)
from teleview.qoe.plan import load_study, make_plan
from teleview.qoe.simulate import simulate

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "qoe" / "study.toml"


@pytest.fixture(scope="module")
def study():
    return load_study(EXAMPLE)


@pytest.fixture(scope="module")
def plan(study):
    return make_plan(study, 4)


@pytest.fixture(scope="module")
def table(study, plan):
    return simulate(study, plan)


def _csv(tmp_path, df, name="data.csv"):
    path = tmp_path / name
    write_table(df, path)
    return path


def test_csv_and_parquet_round_trip(tmp_path, study, plan, table):
    a = load_table(_csv(tmp_path, table), study, plan)
    b = load_table(_csv(tmp_path, table, "data.parquet"), study, plan)
    pd.testing.assert_frame_equal(a, b)
    assert (
        a["time_ns"].dtype == "Int64" and a["time_ns"].dropna().iloc[0] == table["time_ns"].dropna().iloc[0]
    )
    assert list(a["viewpoint"].cat.categories) == ["overhead", "ground"]
    assert len(a) == len(table)


def _fault(tmp_path, study, plan, df, match, complete=False):
    path = _csv(tmp_path, df)
    with pytest.raises(QoEDataError, match=match) as info:
        load_table(path, study, plan, complete=complete)
    assert str(path) in str(info.value)
    return info.value


def _row_of(df, cond):
    """1-based data row of the first row matching ``cond`` (CSV line = row + 1)."""
    return int(df.index[cond][0]) + 1


def test_value_off_the_scale(tmp_path, study, plan, table):
    df = table.copy()
    i = df.index[df.measure == "task_difficulty"][2]
    df.loc[i, "value"] = 7
    err = _fault(
        tmp_path,
        study,
        plan,
        df,
        rf"row {i + 1}, column 'value': task_difficulty = 7 is off the scale: "
        r"expected an integer 1..5 on scale 'difficulty5'",
    )
    assert [x.kind for x in err.issues] == ["off_scale"] and err.issues[0].participant == df.loc[
        i, "participant"
    ]


def test_task_metric_below_its_minimum(tmp_path, study, plan, table):
    df = table.copy()
    i = df.index[df.measure == "time_to_target_s"][0]
    df.loc[i, "value"] = -1.5
    _fault(tmp_path, study, plan, df, rf"row {i + 1}, column 'value': time_to_target_s = -1.5 .*\[0, inf\] s")


def test_count_metric_must_be_an_integer(tmp_path, study, plan, table):
    df = table.copy()
    i = df.index[df.measure == "targets_reached"][1]
    df.loc[i, "value"] = 2.5
    _fault(
        tmp_path,
        study,
        plan,
        df,
        rf"row {i + 1}, column 'value': targets_reached = 2.5 .*an integer in \[0, inf\]",
    )


def test_value_not_a_number_and_empty(tmp_path, study, plan, table):
    df = table.copy().astype({"value": object})
    df.loc[5, "value"] = "four"
    df.loc[9, "value"] = ""
    err = _fault(tmp_path, study, plan, df, r"row 6, column 'value': value 'four' is not a number")
    assert "row 10" not in str(err)  # an empty value is a missing vote, allowed ...
    err = _fault(
        tmp_path, study, plan, df, r"row 6, column 'value': value 'four' is not a number", complete=True
    )
    assert "row 10, column 'value': value empty" in str(err)  # ... unless the table must be complete


def test_a_missing_vote_is_kept_and_counted(tmp_path, study, plan, table):
    df = table.copy().astype({"value": object})
    i = df.index[(df.measure == "task_difficulty") & (df.phase == "test")][3]
    df.loc[i, "value"] = ""
    typed = load_table(_csv(tmp_path, df), study, plan)
    assert len(typed) == len(df) and typed["value"].isna().sum() == 1
    miss = missing_observations(typed, study, plan)
    assert miss[["participant", "measure", "reason"]].values.tolist() == [
        [df.loc[i, "participant"], "task_difficulty", "empty value"]
    ]


def test_censored_column(tmp_path, study, plan, table):
    df = table.copy()
    df["censored"] = 0
    t = df.index[(df.measure == "time_to_target_s") & (df.phase == "test")][0]
    df.loc[t, ["value", "censored"]] = [120.0, 1]
    typed = load_table(_csv(tmp_path, df), study, plan)
    assert typed["censored"].dtype == bool and typed["censored"].tolist() == (df["censored"] == 1).tolist()
    r = df.index[df.measure == "task_difficulty"][0]
    df.loc[r, "censored"] = 1
    df["censored"] = df["censored"].astype(object)
    df.loc[t + 1, "censored"] = "maybe"
    err = _fault(
        tmp_path, study, plan, df, rf"row {r + 1}, column 'censored': censored on rating 'task_difficulty'"
    )
    assert f"row {t + 2}, column 'censored': censored 'maybe'" in str(err)


def test_unknown_participant(tmp_path, study, plan, table):
    df = table.copy()
    df.loc[df.participant == "P03", "participant"] = "P99"
    r = _row_of(df, df.participant == "P99")
    _fault(
        tmp_path,
        study,
        plan,
        df,
        rf"row {r}, column 'participant': unknown participant 'P99' \(not in the plan\)",
    )


def test_duplicate_trial(tmp_path, study, plan, table):
    df = pd.concat([table, table.iloc[[20]]], ignore_index=True)
    m, p, t = table.loc[20, ["measure", "participant", "trial"]]
    _fault(
        tmp_path,
        study,
        plan,
        df,
        rf"row {len(df)}, column 'trial': duplicate: {m} of {p}, trial {t} already "
        r"given on row 21",
    )


def test_missing_cell(tmp_path, study, plan, table):
    df = table.copy()
    drop = (
        (df.participant == "P02")
        & (df.viewpoint == "ground")
        & (df.augmentation == "A3")
        & (df.measure == "task_accomplishment")
        & (df.phase == "test")
    )
    err = _fault(
        tmp_path,
        study,
        plan,
        df[~drop],
        r"no test observation of 'task_accomplishment' for participant "
        r"P02 in condition viewpoint=ground, augmentation=A3",
        complete=True,
    )
    assert [x.kind for x in err.issues] == ["missing_cell"]
    # without complete=True the table is accepted and the missing cell listed, with its planned trial
    typed = load_table(_csv(tmp_path, df[~drop]), study, plan)
    miss = missing_observations(typed, study, plan)
    trial = int(plan[(plan.participant == "P02") & (plan.viewpoint == "ground") & (plan.augmentation == "A3")
                     & (plan.phase == "test")]["trial"].iloc[0])  # fmt: skip
    assert miss[["participant", "trial", "measure", "reason"]].values.tolist() == [
        ["P02", trial, "task_accomplishment", "no row"]
    ]
    assert missing_observations(typed, study)[["participant", "measure"]].values.tolist() == [
        ["P02", "task_accomplishment"]
    ]


def test_unknown_level_and_plan_mismatch(tmp_path, study, plan, table):
    df = table.copy()
    df["augmentation"] = df["augmentation"].astype(object)
    df.loc[3, "augmentation"] = "A4"
    err = _fault(
        tmp_path,
        study,
        plan,
        df,
        r"row 4, column 'augmentation': level 'A4' of factor 'augmentation' is "
        r"not one of \['none', 'A1', 'A2', 'A3'\]",
    )
    df = table.copy()
    i = df.index[(df.phase == "test") & (df.viewpoint == "overhead")][0]
    df.loc[i, "viewpoint"] = "ground"
    err = _fault(tmp_path, study, plan, df, rf"row {i + 1}, column 'viewpoint': levels \('ground', ")
    assert "differ from the plan's ('overhead'," in str(err)


def test_unknown_measure_and_missing_column(tmp_path, study, plan, table):
    df = table.copy()
    df.loc[0, "measure"] = "task_dificulty"
    _fault(tmp_path, study, plan, df, r"row 1, column 'measure': unknown measure 'task_dificulty'")
    _fault(tmp_path, study, plan, table.drop(columns=["phase"]), r"column 'phase': missing column")


def test_ssq_faults(tmp_path, study, plan, table):
    df = table.copy()
    i = df.index[df.measure == "ssq.vertigo"][0]
    df.loc[i, "value"] = 5
    _fault(tmp_path, study, plan, df, rf"row {i + 1}, column 'value': ssq.vertigo = 5 is off the SSQ scale")
    j = df.index[df.measure == "ssq.burping"][0]
    p, ph = table.loc[j, ["participant", "phase"]]
    _fault(
        tmp_path,
        study,
        plan,
        table.drop(index=j),
        rf"SSQ of {p} in phase '{ph}' lacks item\(s\) \['burping'\]",
    )
    df = table.copy()
    df.loc[i, "measure"] = "ssq.dizzy"
    _fault(tmp_path, study, plan, df, rf"row {i + 1}, column 'measure': unknown SSQ item 'dizzy'")


def test_bad_trial_and_time(tmp_path, study, plan, table):
    df = table.copy().astype({"trial": object, "time_ns": object})
    df.loc[2, "trial"] = "2.5"
    df.loc[4, "time_ns"] = "soon"
    err = _fault(tmp_path, study, plan, df, r"row 3, column 'trial': trial '2.5' is not a positive integer")
    assert "row 5, column 'time_ns': time_ns 'soon' is not an integer" in str(err)


def test_without_study_factors_are_inferred(table):
    t = validate(table)
    assert {"viewpoint", "augmentation"} <= set(t.columns)
    with pytest.raises(QoEDataError, match="off the SSQ scale"):
        bad = table.copy()
        bad.loc[bad.index[bad.measure == "ssq.fatigue"][0], "value"] = 9
        validate(bad)


def test_missing_file_and_format(tmp_path):
    with pytest.raises(FileNotFoundError, match="nope.csv: study data file not found"):
        read_table(tmp_path / "nope.csv")
    (tmp_path / "d.xlsx").write_text("x")
    with pytest.raises(ValueError, match=r"unknown table format '.xlsx'"):
        read_table(tmp_path / "d.xlsx")
