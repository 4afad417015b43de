"""Study files and trial plans: Williams squares checked by brute force, reproducible seeded orders."""

from __future__ import annotations

import collections
import itertools
from pathlib import Path

import pytest

from teleview.qoe.plan import StudyError, load_study, make_plan, study_from_dict, williams_square

EXAMPLE = Path(__file__).resolve().parent.parent / "examples" / "qoe" / "study.toml"


@pytest.mark.parametrize("n", range(2, 10))
def test_williams_square_is_latin_and_carryover_balanced(n):
    sq = williams_square(n)
    rows = sq.shape[0]
    assert rows == (n if n % 2 == 0 else 2 * n)
    for r in sq:  # each row a permutation
        assert sorted(r) == list(range(n))
    for col in sq.T:  # each condition in each position equally often
        assert collections.Counter(col) == {c: rows // n for c in range(n)}
    pairs = collections.Counter((a, b) for r in sq for a, b in itertools.pairwise(r))
    expected = 1 if n % 2 == 0 else 2
    assert pairs == {(a, b): expected for a in range(n) for b in range(n) if a != b}


def _study(**head):
    return study_from_dict(
        {
            "study": {"seed": 7, **head},
            "factors": [{"name": "view", "levels": ["o", "g"]}, {"name": "aug", "levels": ["n", "a1", "a2"]}],
            "measures": [{"name": "q", "kind": "rating"}],
        }
    )


def test_example_study_is_the_thesis_design():
    s = load_study(EXAMPLE)
    assert s.factor_names == ("viewpoint", "augmentation")
    assert len(s.conditions()) == 8 and s.ssq_phases == ("pre", "post")
    assert {m.name for m in s.measures} >= {"task_accomplishment", "task_difficulty", "time_to_target_s"}


def test_random_plan_is_complete_reproducible_and_independent_of_group_size():
    s = _study(repetitions=2, training_trials=3)
    a, b = make_plan(s, 5), make_plan(s, 5)
    assert a.equals(b)
    assert make_plan(s, 9).iloc[: len(a)].reset_index(drop=True).equals(a)  # P01..P05 unchanged
    for _, g in a.groupby("participant"):
        assert list(g["trial"]) == list(range(1, len(g) + 1))
        assert (g["phase"].iloc[:3] == "training").all()
        test = g[g["phase"] == "test"]
        assert collections.Counter(zip(test["view"], test["aug"], strict=True)) == {
            c: 2 for c in itertools.product(["o", "g"], ["n", "a1", "a2"])
        }
    orders = {
        tuple(zip(g["view"], g["aug"], strict=True)) for _, g in a[a.phase == "test"].groupby("participant")
    }
    assert len(orders) > 1  # randomised per participant
    assert not make_plan(_study(seed=8, repetitions=2, training_trials=3), 5).equals(a)


def test_latin_square_plan_balances_positions():
    s = _study(order="latin_square")
    p = make_plan(s, 6)  # 6 conditions: one full Williams square
    test = p[p.phase == "test"].copy()
    test["pos"] = test.groupby("participant").cumcount()
    for _, g in test.groupby("pos"):
        assert len(set(zip(g["view"], g["aug"], strict=True))) == 6


def test_block_by_keeps_blocks_contiguous():
    s = _study(block_by="view")
    p = make_plan(s, 4)
    for _, g in p[p.phase == "test"].groupby("participant"):
        views = list(g["view"])
        assert views == sorted(views, key=views.index)  # one run per level
        assert len({v for v, _ in itertools.groupby(views)}) == 2 and len(list(itertools.groupby(views))) == 2


@pytest.mark.parametrize(
    ("doc", "match"),
    [
        ({"study": {"order": "shuffled"}}, r"study.order: 'shuffled' is not one of"),
        ({"study": {"seeed": 1}}, r"\[study\]: unknown field 'seeed' \(did you mean 'seed'\?\)"),
        ({"factors": [{"name": "v", "levels": ["a"]}]}, r"factors\[0\].levels \(v\): expected 2 or more"),
        ({"factors": [{"levels": ["a", "b"]}]}, r"factors\[0\]: missing field 'name'"),
        ({"factors": []}, r"at least one factor"),
        (
            {"measures": [{"name": "q", "scale": "seven"}]},
            r"measures\[0\].scale \(q\): unknown scale 'seven'",
        ),
        ({"measures": [{"name": "q", "kind": "opinion"}]}, r"measures\[0\].kind \(q\): 'opinion'"),
        ({"study": {"block_by": "colour"}}, r"study.block_by: 'colour' is not a factor"),
        ({"study": {"repetitions": 0}}, r"study.repetitions: expected a positive integer"),
        ({"extras": {}}, r"unknown section \[extras\] \(expected one of: factors, measures, scales, ssq, study\)"),
        ({"measures": [{"name": "q", "scael": "acr5"}]}, r"measures\[0\]: unknown field 'scael' \(did you mean 'scale'\?\)"),
        ({"ssq": {"phase": ["pre"]}}, r"\[ssq\]: unknown field 'phase' \(did you mean 'phases'\?\)"),
    ],
)
def test_study_errors_name_the_field(doc, match):
    base = {"factors": [{"name": "v", "levels": ["a", "b"]}]}
    with pytest.raises(StudyError, match=match):
        study_from_dict({**base, **doc}, "s.toml")


def test_load_study_names_the_file(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("[study\nname = 1")
    with pytest.raises(StudyError, match="bad.toml: not valid TOML"):
        load_study(bad)
    with pytest.raises(StudyError, match="missing.toml: study file not found"):
        load_study(tmp_path / "missing.toml")
