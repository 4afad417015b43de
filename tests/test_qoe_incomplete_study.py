"""A study as real ones are: 27 participants, 5 % of the attempts end at the attempt limit without reaching the
target, 2 % of the rating answers missing; simulated, validated, analysed and reported through the command line.

Oracles: the counts and means are recomputed from the CSV with pandas; Kaplan-Meier medians by the product-limit
formula (tests/test_qoe_subject_model.py); the terminal width by measuring the printed lines."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest
from typer.testing import CliRunner

from teleview.cli.main import app

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "qoe" / "study.toml"
RATINGS = ["task_accomplishment", "task_difficulty", "viewpoint_helpfulness", "augmentation_helpfulness"]
runner = CliRunner()


def _ok(args, **kw):
    r = runner.invoke(app, [str(a) for a in args], **kw)
    assert r.exit_code == 0, r.output
    return r.output


@pytest.fixture(scope="module")
def study_files(tmp_path_factory):
    d = tmp_path_factory.mktemp("incomplete")
    plan, data = d / "plan.csv", d / "data.csv"
    _ok(["qoe", "plan", EXAMPLE, "--participants", 27, "--out", plan])
    out = _ok(["qoe", "simulate", EXAMPLE, "--plan", plan, "--failed", 0.05, "--missing", 0.02, "--seed", 4,
               "--out", data])  # fmt: skip
    assert "not reached within 120 s (censored)" in out
    return d, plan, data


def test_the_simulated_study_is_as_incomplete_as_asked(study_files):
    _, plan, data = study_files
    df = pd.read_csv(data)
    attempts = df[df.measure == "targets_reached"]
    failed = df[(df.measure == "time_to_target_s") & (df.censored == 1)]
    assert len(attempts) == len(pd.read_csv(plan))  # every attempt has its row, the failed ones too
    assert 0.02 < len(failed) / len(attempts) < 0.09
    assert (df.loc[failed.index, "value"] == 120).all()
    keys = ["participant", "trial"]
    zero = attempts.merge(failed[keys], on=keys)
    assert (zero["value"] == 0).all()  # a failed attempt reached 0 targets ...
    touch = df[df.measure == "touch_error_cm"].merge(failed[keys], on=keys)
    assert touch.empty  # ... and has no touch error: undefined without a touch
    expected_votes = len(pd.read_csv(plan)) * len(RATINGS)
    votes = df[df.measure.isin(RATINGS)]["value"].notna().sum()
    assert 0.005 < 1 - votes / expected_votes < 0.04


def test_validate_accepts_it_and_counts_what_is_missing(study_files):
    _, plan, data = study_files
    out = _ok(["qoe", "validate", data, "--study", EXAMPLE, "--plan", plan])
    df = pd.read_csv(data)
    n_cens = int(df.censored.sum())
    assert f"time_to_target_s {n_cens}" in out
    test = df[df.phase == "test"]
    empty = int(test[test.measure.isin(RATINGS)]["value"].isna().sum())
    pl = pd.read_csv(plan)
    absent = sum(
        len(pl[pl.phase == "test"]) - int((test.measure == m).sum()) for m in [*RATINGS, "touch_error_cm"]
    )
    touch_absent = len(pl[pl.phase == "test"]) - int((test.measure == "touch_error_cm").sum())
    assert f"touch_error_cm {touch_absent} (no row)" in out
    total = int(out.split(" missing observations")[0].split()[-1])
    absent += len(pl[pl.phase == "test"]) - int((test.measure == "time_near_target_s").sum())
    assert total == empty + absent
    # and the strict reading still exists
    r = runner.invoke(app, ["qoe", "validate", str(data), "--study", str(EXAMPLE), "--complete"])
    assert r.exit_code == 2 and "value empty" in r.output


def test_analyse_and_report_end_to_end(study_files):
    d, plan, data = study_files
    js = d / "analysis.json"
    out = _ok(["qoe", "analyse", data, "--study", EXAMPLE, "--json", js], env={"COLUMNS": "80"})
    lines = out.splitlines()
    assert max(len(x) for x in lines) <= 80 and "…" not in out  # fits the terminal, nothing cut
    assert "augmentation" in out and "P.913 ψ" in out and "Kaplan-Meier" in out
    a = json.loads(js.read_text())
    df = pd.read_csv(data)
    test = df[df.phase == "test"]
    by = {m["measure"]: m for m in a["measures"]}
    for name in RATINGS:
        m = by[name]
        sm = m["subject_model"]
        assert sm is not None and sm["converged"]
        assert sm["votes"] == int(test[test.measure == name]["value"].notna().sum())
        assert m["missing"]["empty_values"] == int(test[test.measure == name]["value"].isna().sum())
        # MOS per condition: every participant with a value there (oracle: pandas on the CSV)
        mean = test[test.measure == name].groupby(["viewpoint", "augmentation"])["value"].mean()
        for row in m["mos"]:
            assert row["mos"] == pytest.approx(mean[(row["viewpoint"], row["augmentation"])])
        # ANOVA over the complete participants only
        assert f"{m['missing']['complete_participants']} of 27" in " ".join(m["notes"]) or not m["notes"]
    t = by["time_to_target_s"]
    cens = test[test.measure == "time_to_target_s"]
    assert sum(r["not_reached"] for r in t["censoring"]) == int(cens.censored.sum()) > 0
    assert any("did not reach the target" in n for n in t["notes"])
    from test_qoe_subject_model import _km_by_hand  # the product-limit formula written out

    for r in t["censoring"]:
        g = cens[(cens.viewpoint == r["viewpoint"]) & (cens.augmentation == r["augmentation"])]
        median, area = _km_by_hand(list(g.value), list(g.censored == 1))
        assert r["km_median"] == pytest.approx(median) and r["restricted_mean"] == pytest.approx(area)
    rep = d / "report"
    _ok(["qoe", "report", data, "--study", EXAMPLE, "--plan", plan, "--out", rep])
    md = (rep / "report.md").read_text()
    assert md.count("Subject model (ITU-T P.913") == len(RATINGS) and "Kaplan-Meier time per condition" in md
    assert "did not reach the target" in md and "participant x condition cell(s) without a value" in md
    assert np.isfinite(by["task_difficulty"]["subject_model"]["max_mos_difference"])
