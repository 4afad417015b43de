"""Study definitions (a TOML file) and per-participant trial plans.

A study file names the within-subject factors and their levels, the measures (ratings on a scale, or task
metrics with a unit and a range), the order scheme, and the training trials::

    [study]
    name = "Viewpoint x augmentation"
    seed = 2021
    order = "random"          # "random" (seeded per participant) or "latin_square" (balanced, Williams 1949)
    repetitions = 1           # test trials per condition
    training_trials = 2
    block_by = "viewpoint"    # optional: conditions grouped in blocks of this factor

    [[factors]]
    name = "viewpoint"
    levels = ["overhead", "ground"]

    [[measures]]
    name = "task_difficulty"
    kind = "rating"           # or "task"
    scale = "difficulty5"     # a preset (acr5, difficulty5, agreement5) or one defined under [scales.NAME]
    question = "How difficult was the task?"

    [[measures]]
    name = "time_to_target_s"
    kind = "task"
    unit = "s"
    min = 0.0

    [ssq]
    phases = ["pre", "post"]

A plan is a table with one row per trial: participant, trial (1-based, training first), phase ("training" or
"test"), block, repetition and one column per factor. Randomised orders are drawn from
``numpy.random.default_rng([seed, participant_index])``, so a participant's order does not depend on how many
participants the plan holds.
"""

from __future__ import annotations

import itertools
import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pandas as pd

from teleview.errors import UserError
from teleview.fields import hint, unknown
from teleview.qoe.questionnaires import PRESET_SCALES, Scale

ORDER_SCHEMES = ("random", "latin_square")
MEASURE_KINDS = ("rating", "task")


class StudyError(UserError, ValueError):
    """A study file that cannot be used; the message names the file and field."""


@dataclass(frozen=True)
class Factor:
    name: str
    levels: tuple[str, ...]


@dataclass(frozen=True)
class Measure:
    name: str
    kind: str  # "rating" or "task"
    scale: Scale | None = None
    unit: str = ""
    min: float | None = None
    max: float | None = None
    question: str = ""
    higher_is_better: bool = True
    integer: bool = False  # task metrics that are counts (default for unit "count")

    def accepts(self, value: float) -> bool:
        if not np.isfinite(value):
            return False
        if self.scale is not None:
            return self.scale.contains(value)
        if self.integer and not float(value).is_integer():
            return False
        if self.min is not None and value < self.min:
            return False
        return not (self.max is not None and value > self.max)

    def expected(self) -> str:
        if self.scale is not None:
            return f"an integer {self.scale.low}..{self.scale.high} on scale {self.scale.name!r}"
        lo = "-inf" if self.min is None else f"{self.min:g}"
        hi = "inf" if self.max is None else f"{self.max:g}"
        what = "an integer" if self.integer else "a number"
        return f"{what} in [{lo}, {hi}]" + (f" {self.unit}" if self.unit else "")


@dataclass(frozen=True)
class Study:
    name: str
    factors: tuple[Factor, ...]
    measures: tuple[Measure, ...] = ()
    seed: int = 0
    order: str = "random"
    repetitions: int = 1
    training_trials: int = 0
    block_by: str | None = None
    ssq_phases: tuple[str, ...] = ()
    source: str = "<study>"

    @property
    def factor_names(self) -> tuple[str, ...]:
        return tuple(f.name for f in self.factors)

    def conditions(self) -> list[tuple[str, ...]]:
        """Full factorial of the factor levels, first factor slowest."""
        return list(itertools.product(*[f.levels for f in self.factors]))

    def measure(self, name: str) -> Measure:
        for m in self.measures:
            if m.name == name:
                return m
        raise KeyError(name)


def _fields(table: dict, allowed: set[str], where: str, path: str) -> None:
    """Reject misspelled options instead of ignoring them."""
    if not isinstance(table, dict):
        raise StudyError(f"{path}: {where}: expected a table, got {table!r}")
    for key in unknown(table, allowed):
        raise StudyError(f"{path}: {where}: unknown field {key!r} ({hint(key, allowed)})")


#: the largest study this reads: levels per factor, conditions (the product of the levels), repetitions, training
#: trials and points on a rating scale
MAX_LEVELS = 100
MAX_CONDITIONS = 10_000
MAX_REPETITIONS = 100
MAX_TRAINING_TRIALS = 1000
MAX_SCALE_POINTS = 101


def _finite(table: dict, key: str, where: str, path: str) -> float | None:
    if key not in table:
        return None
    v = table[key]
    if isinstance(v, bool) or not isinstance(v, int | float) or not np.isfinite(float(v)):
        raise StudyError(f"{path}: {where}.{key}: expected a finite number, got {v!r}")
    return float(v)


def _integer(table: dict, key: str, where: str, path: str, default: int, low: int, high: int) -> int:
    v = table.get(key, default)
    if isinstance(v, bool) or not isinstance(v, int) or not low <= v <= high:
        raise StudyError(f"{path}: {where}.{key}: expected an integer from {low} to {high}, got {v!r}")
    return v


def _req(table: dict, key: str, kind, where: str, path: str):
    if key not in table:
        raise StudyError(f"{path}: {where}: missing field {key!r}")
    v = table[key]
    if not isinstance(v, kind) or isinstance(v, bool) and kind is not bool:
        raise StudyError(f"{path}: {where}.{key}: expected {getattr(kind, '__name__', kind)}, got {v!r}")
    return v


def load_study(path: str | Path) -> Study:
    """Read a study TOML file (format in the module docstring). Raises StudyError naming the field."""
    path = Path(path)
    try:
        doc = tomllib.loads(path.read_text(encoding="utf-8"))
    except FileNotFoundError:
        raise StudyError(f"{path}: study file not found") from None
    except IsADirectoryError:
        raise StudyError(f"{path}: is a folder (expected a study TOML file)") from None
    except UnicodeDecodeError as exc:
        raise StudyError(f"{path}: not UTF-8 text (byte {exc.start}); expected a study TOML file") from None
    except tomllib.TOMLDecodeError as exc:
        raise StudyError(f"{path}: not valid TOML: {exc}") from None
    return study_from_dict(doc, str(path))


def study_from_dict(doc: dict, path: str = "<study>") -> Study:
    known_top = {"study", "factors", "measures", "scales", "ssq"}
    for key in unknown(doc, known_top):
        raise StudyError(f"{path}: unknown section [{key}] ({hint(key, known_top)})")
    head = doc.get("study", {})
    known_head = {"name", "seed", "order", "repetitions", "training_trials", "block_by"}
    for key in unknown(head, known_head):
        raise StudyError(f"{path}: [study]: unknown field {key!r} ({hint(key, known_head)})")
    order = head.get("order", "random")
    if order not in ORDER_SCHEMES:
        raise StudyError(f"{path}: study.order: {order!r} is not one of {list(ORDER_SCHEMES)}")
    facs = doc.get("factors")
    if not isinstance(facs, list) or not facs:
        raise StudyError(f"{path}: [[factors]]: at least one factor with name and levels is required")
    factors = []
    for i, f in enumerate(facs):
        where = f"factors[{i}]"
        _fields(f, {"name", "levels"}, where, path)
        name = _req(f, "name", str, where, path)
        levels = _req(f, "levels", list, where, path)
        if len(levels) < 2 or not all(isinstance(x, str) for x in levels) or len(set(levels)) != len(levels):
            raise StudyError(
                f"{path}: {where}.levels ({name}): expected 2 or more distinct strings, got {levels!r}"
            )
        if len(levels) > MAX_LEVELS:
            raise StudyError(
                f"{path}: {where}.levels ({name}): expected at most {MAX_LEVELS} levels, got {len(levels)}"
            )
        factors.append(Factor(name, tuple(levels)))
    names = [f.name for f in factors]
    conditions = int(np.prod([len(f.levels) for f in factors], dtype=float))
    if conditions > MAX_CONDITIONS:
        raise StudyError(
            f"{path}: [[factors]]: {conditions} conditions (the product of the levels); expected at most "
            f"{MAX_CONDITIONS}"
        )
    if len(set(names)) != len(names):
        raise StudyError(f"{path}: [[factors]]: duplicate factor names in {names}")
    scales = dict(PRESET_SCALES)
    for sname, s in doc.get("scales", {}).items():
        where = f"scales.{sname}"
        _fields(s, {"low", "high", "anchors"}, where, path)
        low = _integer(s, "low", where, path, 1, -1000, 1000)
        high = _integer(s, "high", where, path, 5, -1000, 1000)
        if high - low + 1 > MAX_SCALE_POINTS:
            raise StudyError(
                f"{path}: {where}: expected at most {MAX_SCALE_POINTS} points, got {low}..{high}"
            )
        anchors = s.get("anchors", ())
        if not isinstance(anchors, list | tuple) or not all(isinstance(a, str) for a in anchors):
            raise StudyError(f"{path}: {where}.anchors: expected a list of strings, got {anchors!r}")
        try:
            scales[sname] = Scale(sname, low, high, tuple(anchors))
        except (ValueError, TypeError) as exc:
            raise StudyError(f"{path}: {where}: {exc}") from None
    measures = []
    for i, m in enumerate(doc.get("measures", [])):
        where = f"measures[{i}]"
        _fields(
            m,
            {"name", "kind", "scale", "unit", "min", "max", "question", "higher_is_better", "integer"},
            where,
            path,
        )
        name = _req(m, "name", str, where, path)
        kind = m.get("kind", "rating")
        if kind not in MEASURE_KINDS:
            raise StudyError(f"{path}: {where}.kind ({name}): {kind!r} is not one of {list(MEASURE_KINDS)}")
        scale = None
        if kind == "rating":
            sname = m.get("scale", "acr5")
            if sname not in scales:
                raise StudyError(
                    f"{path}: {where}.scale ({name}): unknown scale {sname!r}; known: {sorted(scales)}"
                )
            scale = scales[sname]
        lo, hi = _finite(m, "min", where, path), _finite(m, "max", where, path)
        if lo is not None and hi is not None and not lo < hi:
            raise StudyError(f"{path}: {where} ({name}): expected min < max, got min {lo:g}, max {hi:g}")
        measures.append(
            Measure(
                name=name,
                kind=kind,
                scale=scale,
                unit=str(m.get("unit", "")),
                min=lo,
                max=hi,
                question=str(m.get("question", "")),
                higher_is_better=bool(m.get("higher_is_better", True)),
                integer=bool(m.get("integer", m.get("unit") == "count")),
            )
        )
    if len({m.name for m in measures}) != len(measures):
        raise StudyError(f"{path}: [[measures]]: duplicate measure names")
    block_by = head.get("block_by")
    if block_by is not None and block_by not in names:
        raise StudyError(f"{path}: study.block_by: {block_by!r} is not a factor ({names})")
    reps = head.get("repetitions", 1)
    training = head.get("training_trials", 0)
    for key, v in (("repetitions", reps), ("training_trials", training)):
        if isinstance(v, bool) or not isinstance(v, int) or v < (1 if key == "repetitions" else 0):
            raise StudyError(
                f"{path}: study.{key}: expected a {'positive' if key == 'repetitions' else 'non-negative'} integer, got {v!r}"
            )
    reps = _integer(head, "repetitions", "study", path, 1, 1, MAX_REPETITIONS)
    training = _integer(head, "training_trials", "study", path, 0, 0, MAX_TRAINING_TRIALS)
    seed = _integer(head, "seed", "study", path, 0, 0, 2**63 - 1)
    ssq = doc.get("ssq", {})
    _fields(ssq, {"phases"}, "[ssq]", path)
    phases = tuple(ssq.get("phases", ()))
    return Study(
        name=str(head.get("name", Path(path).stem)),
        factors=tuple(factors),
        measures=tuple(measures),
        seed=seed,
        order=order,
        repetitions=reps,
        training_trials=training,
        block_by=block_by,
        ssq_phases=phases,
        source=path,
    )


def williams_square(n: int) -> np.ndarray:
    """Balanced Latin square (Williams 1949) for ``n`` conditions: (n, n) for even n, (2n, n) for odd n.

    Every condition takes every position equally often, and every ordered pair of distinct conditions is
    adjacent equally often (once for even n, twice over the 2n rows for odd n): first-order carryover balance.
    """
    if n < 1:
        raise ValueError("n must be positive")
    first = [0]
    lo, hi = 1, n - 1
    for j in range(1, n):
        if j % 2 == 1:
            first.append(lo)
            lo += 1
        else:
            first.append(hi)
            hi -= 1
    rows = np.array([[(c + r) % n for c in first] for r in range(n)], dtype=int)
    if n % 2 == 1:
        rows = np.vstack([rows, rows[:, ::-1]])
    return rows


def participant_ids(n: int) -> list[str]:
    width = max(2, len(str(n)))
    return [f"P{i + 1:0{width}d}" for i in range(n)]


def make_plan(study: Study, n_participants: int) -> pd.DataFrame:
    """One row per trial for ``n_participants`` (columns in the module docstring)."""
    if n_participants < 1:
        raise ValueError(f"n_participants must be at least 1, got {n_participants}")
    conds = study.conditions()
    names = study.factor_names
    rows = []
    for p_index, pid in enumerate(participant_ids(n_participants)):
        rng = np.random.default_rng([study.seed, p_index])
        order = _participant_order(study, conds, p_index, rng)
        trial = 0
        for t in range(study.training_trials):
            trial += 1
            c = conds[int(rng.integers(len(conds)))]
            rows.append(
                {
                    "participant": pid,
                    "trial": trial,
                    "phase": "training",
                    "block": 0,
                    "repetition": t + 1,
                    **dict(zip(names, c, strict=True)),
                }
            )
        for block, rep, c in order:
            trial += 1
            rows.append(
                {
                    "participant": pid,
                    "trial": trial,
                    "phase": "test",
                    "block": block,
                    "repetition": rep,
                    **dict(zip(names, c, strict=True)),
                }
            )
    return pd.DataFrame(rows, columns=["participant", "trial", "phase", "block", "repetition", *names])


def _participant_order(study: Study, conds, p_index: int, rng: np.random.Generator):
    """(block, repetition, condition) in presentation order for one participant."""
    names = study.factor_names
    if study.block_by is None:
        groups = [list(range(len(conds)))]
    else:
        bi = names.index(study.block_by)
        levels = next(f.levels for f in study.factors if f.name == study.block_by)
        groups = [[i for i, c in enumerate(conds) if c[bi] == lv] for lv in levels]
    # order the blocks, then the conditions inside each block
    if study.order == "latin_square":
        sq = williams_square(len(groups))
        block_seq = [groups[i] for i in sq[p_index % sq.shape[0]]]
    else:
        block_seq = [groups[i] for i in rng.permutation(len(groups))]
    out = []
    for b, group in enumerate(block_seq, start=1):
        for rep in range(1, study.repetitions + 1):
            if study.order == "latin_square":
                sq = williams_square(len(group))
                row = sq[(p_index + (rep - 1)) % sq.shape[0]]
                seq = [group[i] for i in row]
            else:
                seq = [group[i] for i in rng.permutation(len(group))]
            out += [(b, rep, conds[i]) for i in seq]
    return out


def conditions_label(levels: tuple[str, ...]) -> str:
    return " / ".join(levels)
