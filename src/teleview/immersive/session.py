"""A QoE study session of the remote task (Papers IV, V): one participant's planned trials (training first, then the
test conditions), one attempt per trial, questionnaires between attempts, every observation appended to the QoE long
table the moment it exists, so a crash never loses a finished attempt.

This module knows nothing of teleview.qoe (a sibling layer): the console builds a session from a study and a plan
(:func:`teleview.console.immersive_app.load_study_session`) and hands it plain data. Row columns follow the long
table of :mod:`teleview.qoe.data`: participant, trial, phase, one column per factor, measure, value, time_ns.
"""

from __future__ import annotations

import csv
import math
import os
import time
from dataclasses import dataclass, field
from pathlib import Path

from teleview.errors import UserError

from .control import AUGMENTATIONS, VIEWPOINTS
from .task import AttemptMetrics

__all__ = [
    "IMPLICIT_MEASURES",
    "attempt_measures",
    "Trial",
    "Question",
    "CsvRowSink",
    "StudySession",
    "SessionError",
]

#: the implicit metrics of one attempt, as measure names of the study file (examples/qoe/study.toml)
IMPLICIT_MEASURES = ("targets_reached", "time_to_target_s", "time_near_target_s", "touch_error_cm")
TASK_FACTORS = ("viewpoint", "augmentation")


class SessionError(UserError, ValueError):
    """A session step or answer that does not fit the session; the text says what was expected."""


def attempt_measures(metrics: AttemptMetrics, attempt_s: float | None = None) -> dict[str, float]:
    """The thesis's implicit metrics of one attempt: targets reached, and over the touched targets the mean time to
    reach one (s), the mean time spent near one before touching it (s), and the mean touch error (cm). Without a
    touch only ``targets_reached`` (0) has a value, and with ``attempt_s`` (how long the attempt ran, s) the time to
    target is that time, censored: the target was not reached within it (see :data:`CENSORED`)."""
    out = {"targets_reached": float(metrics.targets_reached)}
    t = metrics.touches
    if not t and attempt_s is not None:
        out["time_to_target_s"] = float(attempt_s)
    if t:
        out["time_to_target_s"] = sum(e.time_to_reach_s for e in t) / len(t)
        out["time_near_target_s"] = sum(e.time_near_s for e in t) / len(t)
        out["touch_error_cm"] = 100.0 * sum(e.touch_error_m for e in t) / len(t)
    return out


@dataclass(frozen=True)
class Trial:
    participant: str
    trial: int
    phase: str  # "training" or "test"
    levels: dict[str, str]


@dataclass(frozen=True)
class Question:
    """A rating question (integer answers ``low``..``high``) or an SSQ item (0..3)."""

    name: str
    text: str
    low: int
    high: int
    anchors: tuple[str, ...] = ()


#: the measures :func:`attempt_measures` gives as a lower bound when no target was reached (``censored`` = 1)
CENSORED = ("time_to_target_s",)


class CsvRowSink:
    """Appends long-table rows to a CSV file; each :meth:`append` is written, flushed and fsynced before it returns.
    An existing file is continued only if its header is the same."""

    def __init__(self, path: str | Path, factors: tuple[str, ...]):
        self.path = Path(path)
        self.columns = ["participant", "trial", "phase", *factors, "measure", "value", "time_ns", "censored"]
        if self.path.exists() and self.path.stat().st_size > 0:
            with self.path.open(newline="") as f:
                header = next(csv.reader(f), [])
            if header != self.columns:
                raise SessionError(f"{self.path}: existing header {header} is not {self.columns}")
        else:
            self.path.parent.mkdir(parents=True, exist_ok=True)
            self._write([self.columns])
        self.rows_written = 0

    def _write(self, rows) -> None:
        with self.path.open("a", newline="") as f:
            csv.writer(f).writerows(rows)
            f.flush()
            os.fsync(f.fileno())

    def append(self, rows: list[dict]) -> None:
        self._write([[r.get(c, "") for c in self.columns] for r in rows])
        self.rows_written += len(rows)


@dataclass
class StudySession:
    """Steps: SSQ ``pre`` (if asked), then per trial an attempt and its ratings, then SSQ ``post`` (if asked).

    ``step()`` describes the current step for the page; :meth:`start_attempt`, :meth:`finish_attempt` and
    :meth:`answer` advance it. ``measures``: the implicit measures the study records (others are not written).
    """

    trials: list[Trial]
    factors: tuple[str, ...]
    ratings: list[Question]
    ssq_items: list[Question]
    ssq_phases: tuple[str, ...]
    sink: CsvRowSink
    measures: tuple[str, ...] = IMPLICIT_MEASURES
    attempt_limit_s: float = 120.0
    ssq_prefix: str = "ssq."
    _steps: list[tuple[str, object]] = field(default_factory=list, init=False)
    _k: int = field(default=0, init=False)
    attempt_started_s: float | None = field(default=None, init=False)

    def __post_init__(self) -> None:
        if not self.trials:
            raise SessionError("the plan has no trials for this participant")
        for t in self.trials:
            bad = {f: t.levels.get(f) for f in TASK_FACTORS if t.levels.get(f) not in _ALLOWED[f]}
            if bad:
                raise SessionError(
                    f"trial {t.trial} of {t.participant}: the remote task cannot show {bad} "
                    f"(viewpoints {list(VIEWPOINTS)}, augmentations {list(AUGMENTATIONS)})"
                )
        if "pre" in self.ssq_phases:
            self._steps.append(("ssq", "pre"))
        for t in self.trials:
            self._steps.append(("attempt", t))
            if self.ratings:
                self._steps.append(("ratings", t))
        if "post" in self.ssq_phases:
            self._steps.append(("ssq", "post"))

    @property
    def done(self) -> bool:
        return self._k >= len(self._steps)

    @property
    def kind(self) -> str:
        return "done" if self.done else self._steps[self._k][0]

    @property
    def attempting(self) -> bool:
        return self.kind == "attempt" and self.attempt_started_s is not None

    def step(self) -> dict:
        """The current step, JSON-ready, for the page."""
        if self.done:
            return {"kind": "done", "rows_written": self.sink.rows_written}
        kind, what = self._steps[self._k]
        out = {"kind": kind, "index": self._k, "steps": len(self._steps)}
        if kind == "ssq":
            out |= {
                "phase": what,
                "questions": [q.__dict__ | {"anchors": list(q.anchors)} for q in self.ssq_items],
            }
        else:
            out |= {"trial": what.trial, "phase": what.phase, "levels": dict(what.levels)}
            if kind == "ratings":
                out["questions"] = [q.__dict__ | {"anchors": list(q.anchors)} for q in self.ratings]
            else:
                out |= {"running": self.attempt_started_s is not None, "limit_s": self.attempt_limit_s}
        return out

    def _expect(self, kind: str):
        if self.kind != kind:
            raise SessionError(f"the session expects {self.kind!r} now, not {kind!r}")
        return self._steps[self._k][1]

    def _row(self, trial: Trial | None, phase: str, measure: str, value: float, t_ns: int) -> dict:
        row = {
            "participant": self._participant(),
            "phase": phase,
            "measure": measure,
            "value": value,
            "time_ns": t_ns,
        }
        if trial is not None:
            row["trial"] = trial.trial
            row |= {f: trial.levels.get(f, "") for f in self.factors}
        return row

    def _participant(self) -> str:
        return self.trials[0].participant

    def start_attempt(self, task, now_s: float | None = None) -> Trial:
        """Set the task to the trial's viewpoint and augmentation and start a fresh attempt."""
        trial = self._expect("attempt")
        if self.attempt_started_s is not None:
            raise SessionError(f"the attempt of trial {trial.trial} is already running")
        task.set_viewpoint(trial.levels["viewpoint"])
        task.set_augmentation(trial.levels["augmentation"])
        task.new_attempt()
        self.attempt_started_s = time.monotonic() if now_s is None else now_s
        return trial

    def attempt_over(self, task, now_s: float | None = None) -> bool:
        """True when the running attempt has reached every target or its time limit."""
        if not self.attempting:
            return False
        now = time.monotonic() if now_s is None else now_s
        return task.run.done or now - self.attempt_started_s >= self.attempt_limit_s

    def finish_attempt(self, task, t_ns: int | None = None) -> list[dict]:
        """End the running attempt: append its implicit metrics (written and synced) and move on."""
        trial = self._expect("attempt")
        if self.attempt_started_s is None:
            raise SessionError(f"the attempt of trial {trial.trial} has not started")
        t_ns = time.time_ns() if t_ns is None else t_ns
        ran_s = min(max(0.0, time.monotonic() - self.attempt_started_s), self.attempt_limit_s)
        values = attempt_measures(task.run.metrics, ran_s)
        missed = not task.run.metrics.touches
        rows = [self._row(trial, trial.phase, m, v, t_ns) for m, v in values.items() if m in self.measures]
        for r in rows:
            if missed and r["measure"] in CENSORED:
                r["censored"] = 1  # not reached within the attempt: the value is how long it ran
        self.sink.append(rows)
        self.attempt_started_s = None
        self._k += 1
        return rows

    def answer(self, kind: str, values: dict, t_ns: int | None = None) -> list[dict]:
        """Record the page's answers to the current questionnaire (every question, each an integer in range)."""
        what = self._expect(kind)
        questions = self.ratings if kind == "ratings" else self.ssq_items
        expected = {q.name: q for q in questions}
        if set(values) != set(expected):
            missing, extra = sorted(set(expected) - set(values)), sorted(set(values) - set(expected))
            raise SessionError(f"{kind} answers: missing {missing}, unexpected {extra}")
        for name, v in values.items():
            q = expected[name]
            if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or v != int(v):
                raise SessionError(f"answer {name!r} must be an integer, got {v!r}")
            if not q.low <= v <= q.high:
                raise SessionError(f"answer {name!r} must lie in {q.low}..{q.high}, got {v}")
        t_ns = time.time_ns() if t_ns is None else t_ns
        if kind == "ratings":
            rows = [self._row(what, what.phase, n, int(values[n]), t_ns) for n in expected]
        else:
            rows = [self._row(None, what, self.ssq_prefix + n, int(values[n]), t_ns) for n in expected]
        self.sink.append(rows)
        self._k += 1
        return rows


_ALLOWED = {"viewpoint": VIEWPOINTS, "augmentation": AUGMENTATIONS}
