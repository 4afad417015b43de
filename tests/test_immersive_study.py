"""The QoE task mode (issue 8 item 4): a scripted short session writes the expected rows, each attempt's rows are on
disk before the next step, the result passes teleview.qoe's own validation against the study and plan, and a plan
that does not match the study is refused with the reason.

Oracles: hand-computed metrics of scripted (teleported) touches; teleview.qoe.data.load_table as the validator."""

from __future__ import annotations

import asyncio
import json
from pathlib import Path

import aiohttp
import pandas as pd
import pytest

from teleview.console.immersive_app import PlanMismatch, load_study_session, make_immersive
from teleview.immersive.remote import RemoteTask
from teleview.immersive.session import attempt_measures
from teleview.immersive.task import VehicleState
from teleview.qoe.data import load_table
from teleview.qoe.plan import load_study, make_plan

STUDY = Path(__file__).resolve().parent.parent / "examples" / "qoe" / "study.toml"


def _plan(tmp_path, trials: int | None):
    study = load_study(STUDY)
    plan = make_plan(study, 2)
    keep = plan[plan["participant"] == plan["participant"].iloc[0]]
    if trials is not None:
        keep = keep[keep["trial"] <= trials]
    path = tmp_path / "plan.csv"
    keep.to_csv(path, index=False)
    return path, keep


@pytest.fixture
def full_plan(tmp_path):
    """Participant P01's whole plan from `teleview qoe plan`: 2 training trials, then the 8 conditions."""
    return _plan(tmp_path, None)


@pytest.fixture
def short_plan(tmp_path):
    """Participant P01's first 3 trials (the 2 training trials and 1 test trial)."""
    return _plan(tmp_path, 3)


def _touch_all(task: RemoteTask, t0_ns: int, every_s: float) -> list[float]:
    """Teleport the bumper onto each target in the task's order, ``every_s`` apart; returns the touch times (s)."""
    times = []
    for k in range(len(task.targets)):
        tgt = task.targets[task.run.active]
        t_ns = t0_ns + int((k + 1) * every_s * 1e9)
        ev = task.run.update(t_ns, VehicleState(tgt[0] - task.params.front_m, tgt[1], 0.0))
        assert ev is not None
        times.append(ev.time_to_reach_s)
    return times


def test_a_scripted_session_writes_the_expected_rows_and_qoe_accepts_them(full_plan, tmp_path):
    plan_path, plan = full_plan
    pid = str(plan["participant"].iloc[0])
    out = tmp_path / "data.csv"
    session = load_study_session(STUDY, plan_path, pid, out)
    task = RemoteTask(seed=4, width=32, height=18, targets=3)
    assert session.step()["kind"] == "ssq" and session.step()["phase"] == "pre"
    ssq = {q.name: 0 for q in session.ssq_items}
    ssq["eyestrain"] = 2
    session.answer("ssq", ssq, t_ns=1)
    for k, row in enumerate(plan.itertuples(index=False)):
        step = session.step()
        assert step["kind"] == "attempt" and step["trial"] == row.trial
        session.start_attempt(task, now_s=0.0)
        assert (task.viewpoint, task.augmentation) == (row.viewpoint, row.augmentation)
        t0 = task.run._since_ns
        times = _touch_all(task, t0, every_s=2.0 + 0.1 * k)
        assert session.attempt_over(task, now_s=1.0)  # every target reached
        rows = session.finish_attempt(task, t_ns=t0 + 10**10)
        # the attempt's rows are on disk now, before any further step (a crash cannot lose them)
        on_disk = pd.read_csv(out, dtype={"participant": str})
        got = on_disk[(on_disk["trial"] == row.trial) & (on_disk["measure"] == "targets_reached")]
        assert list(got["value"]) == [3]
        values = {r["measure"]: r["value"] for r in rows}
        # each touch came every_s after the previous: the mean time to reach is every_s; teleported touches have
        # zero error and no time near the target beforehand
        assert values["time_to_target_s"] == pytest.approx(2.0 + 0.1 * k)
        assert times == pytest.approx([2.0 + 0.1 * k] * 3)
        assert values["touch_error_cm"] == pytest.approx(0.0, abs=1e-9)
        assert values["time_near_target_s"] == pytest.approx(0.0)
        assert session.step()["kind"] == "ratings"
        session.answer("ratings", {q.name: 1 + (k + i) % 5 for i, q in enumerate(session.ratings)})
    assert session.step()["kind"] == "ssq" and session.step()["phase"] == "post"
    session.answer("ssq", {q.name: 1 for q in session.ssq_items})
    assert session.done and session.step()["kind"] == "done"
    study = load_study(STUDY)
    table = load_table(
        out, study, plan
    )  # teleview.qoe's validator: raises on any fault, naming row and column
    n_ratings = sum(m.kind == "rating" for m in study.measures)
    assert len(plan) == 10 and len(table) == 16 + 10 * (4 + n_ratings) + 16
    assert set(table.loc[table["phase"] == "pre", "measure"]) == {f"ssq.{q.name}" for q in session.ssq_items}


def test_answers_and_steps_out_of_turn_are_refused(short_plan, tmp_path):
    from teleview.immersive.session import SessionError

    plan_path, plan = short_plan
    session = load_study_session(STUDY, plan_path, str(plan["participant"].iloc[0]), tmp_path / "d.csv")
    task = RemoteTask(seed=0, width=32, height=18, targets=2)
    with pytest.raises(SessionError, match="expects 'ssq' now, not 'attempt'"):
        session.start_attempt(task)
    with pytest.raises(SessionError, match="missing"):
        session.answer("ssq", {"nausea": 1})
    full = {q.name: 0 for q in session.ssq_items}
    with pytest.raises(SessionError, match=r"must lie in 0\.\.3"):
        session.answer("ssq", full | {"nausea": 4})
    with pytest.raises(SessionError, match="must be an integer"):
        session.answer("ssq", full | {"nausea": 1.5})
    session.answer("ssq", full)
    with pytest.raises(SessionError, match="has not started"):
        session.finish_attempt(task)
    session.start_attempt(task, now_s=0.0)
    assert not session.attempt_over(task, now_s=60.0)
    assert session.attempt_over(task, now_s=120.0)  # the time limit ends an attempt without touches
    rows = session.finish_attempt(task)
    # no target reached: the time to target is recorded as the attempt's time limit, censored (a lower bound)
    assert [r["measure"] for r in rows] == ["targets_reached", "time_to_target_s"] and rows[0]["value"] == 0
    assert rows[1]["value"] == 120.0 and rows[1]["censored"] == 1 and "censored" not in rows[0]
    assert attempt_measures(task.run.metrics) == {"targets_reached": 0.0}
    assert attempt_measures(task.run.metrics, 42.0) == {"targets_reached": 0.0, "time_to_target_s": 42.0}


def test_a_plan_that_does_not_match_the_study_is_refused_with_the_reason(short_plan, tmp_path):
    plan_path, plan = short_plan
    pid = str(plan["participant"].iloc[0])
    bad = plan.copy()
    bad.loc[bad.index[1], "augmentation"] = "A9"
    bad.to_csv(tmp_path / "bad_level.csv", index=False)
    with pytest.raises(PlanMismatch, match=r"row 2, column 'augmentation': level 'A9' is not one of"):
        load_study_session(STUDY, tmp_path / "bad_level.csv", pid, tmp_path / "d.csv")
    other = plan.drop(columns=["viewpoint"]).assign(lighting="dim")
    other.to_csv(tmp_path / "other_study.csv", index=False)
    with pytest.raises(PlanMismatch) as exc:
        load_study_session(STUDY, tmp_path / "other_study.csv", pid, tmp_path / "d.csv")
    assert "columns ['viewpoint'] missing" in str(exc.value) and "['lighting'] are not factors" in str(
        exc.value
    )
    with pytest.raises(PlanMismatch, match="participant 'P99' is not in the plan"):
        load_study_session(STUDY, plan_path, "P99", tmp_path / "d.csv")
    with pytest.raises(PlanMismatch, match="plan file not found"):
        load_study_session(STUDY, tmp_path / "nope.csv", pid, tmp_path / "d.csv")
    assert not (tmp_path / "d.csv").exists()  # nothing written for a refused plan


def test_the_study_runs_over_the_websocket(short_plan, tmp_path):
    plan_path, plan = short_plan
    out = tmp_path / "ws.csv"
    session = load_study_session(STUDY, plan_path, str(plan["participant"].iloc[0]), out, attempt_limit_s=0.5)

    async def main():
        server = make_immersive(width=64, height=36, rate_hz=20, port=0, session=session, targets=2)
        url = await server.start()
        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(url + "ws") as ws:

                async def text():
                    while True:  # skip the video chunks
                        msg = await ws.receive(timeout=20)
                        if msg.type == aiohttp.WSMsgType.TEXT:
                            return json.loads(msg.data)

                async def next_step():
                    while True:
                        msg = await text()
                        if msg["type"] in ("study_step", "hello"):
                            return msg["study"] if msg["type"] == "hello" else msg
                        if msg["type"] == "error":
                            raise AssertionError(msg["message"])

                step = await next_step()
                assert step["kind"] == "ssq"
                names = [q["name"] for q in step["questions"]]
                await ws.send_str(
                    json.dumps({"type": "answers", "kind": "ssq", "values": dict.fromkeys(names, 0)})
                )
                step = await next_step()
                assert step["kind"] == "attempt" and not step["running"]
                await ws.send_str(json.dumps({"type": "study", "action": "start"}))
                step = await next_step()
                assert step["kind"] == "attempt" and step["running"]
                step = await next_step()  # the 0.5 s limit ends the attempt: its rows are written
                assert step["kind"] == "ratings"
                await ws.send_str(json.dumps({"type": "answers", "kind": "ratings", "values": {"x": 1}}))
                err = await text()
                while err["type"] != "error":
                    err = await text()
                assert "missing" in err["message"]
                assert server.control_errors == 1
        finally:
            await server.stop()

    asyncio.run(main())
    rows = pd.read_csv(out)
    assert list(rows["measure"][16:]) == ["targets_reached", "time_to_target_s"] and rows["value"].iloc[16] == 0
    assert rows["censored"].iloc[17] == 1 and 0 < rows["value"].iloc[17] <= 120  # how long the attempt ran


def test_qoe_run_refuses_a_mismatched_plan_on_the_command_line(short_plan, tmp_path):
    from typer.testing import CliRunner

    from teleview.cli.main import app

    plan_path, plan = short_plan
    bad = plan.assign(viewpoint="drone")
    bad.to_csv(tmp_path / "bad.csv", index=False)
    pid = str(plan["participant"].iloc[0])
    res = CliRunner().invoke(
        app, ["qoe", "run", str(tmp_path / "bad.csv"), "--study", str(STUDY), "--participant", pid]
    )
    assert res.exit_code == 2
    assert "level 'drone' is not one of ['overhead', 'ground']" in res.output


def test_qoe_report_runs_on_two_scripted_sessions(tmp_path):
    """Two participants' sessions appended to one table (two `teleview qoe run`), then `teleview qoe report`."""
    from typer.testing import CliRunner

    from teleview.cli.main import app

    plan = make_plan(load_study(STUDY), 2)
    plan_path = tmp_path / "plan.csv"
    plan.to_csv(plan_path, index=False)
    out = tmp_path / "data.csv"
    for p_index, pid in enumerate(sorted(set(plan["participant"]))):
        session = load_study_session(STUDY, plan_path, pid, out)
        task = RemoteTask(seed=2, width=32, height=18, targets=2)
        session.answer("ssq", {q.name: 0 for q in session.ssq_items})
        while session.kind == "attempt":
            k = session.step()["trial"]
            session.start_attempt(task, now_s=0.0)
            _touch_all(task, task.run._since_ns, every_s=1.0 + 0.2 * ((k + p_index) % 4))
            session.finish_attempt(task)
            session.answer(
                "ratings", {q.name: 1 + (k + i + p_index) % 5 for i, q in enumerate(session.ratings)}
            )
        session.answer("ssq", {q.name: p_index for q in session.ssq_items})
        assert session.done
    res = CliRunner().invoke(
        app,
        [
            "qoe",
            "report",
            str(out),
            "--study",
            str(STUDY),
            "--plan",
            str(plan_path),
            "--out",
            str(tmp_path / "r"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert any((tmp_path / "r").iterdir())
