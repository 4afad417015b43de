"""Many frames' stage times and flags, summed up one way for the command line, the console and the benchmarks."""

from __future__ import annotations

import collections
from collections.abc import Iterable, Mapping

import numpy as np

__all__ = ["StageReport"]


class StageReport:
    """Stage times (ms) and flags of the frames added, and their statistics. ``window``: keep only the last this
    many frames (a live figure); None keeps every frame. Flags are counted by kind (the fixed word before the
    colon of :class:`~teleview.views.pipeline_io.Flag`)."""

    def __init__(self, window: int | None = None):
        self.window = window
        self.frames = 0
        self._ms: dict[str, collections.deque[float]] = {}
        self.flag_kinds: collections.Counter[str] = collections.Counter()

    def add(self, stage_ms: Mapping[str, float], flags: Iterable[str] = ()) -> None:
        """One frame's stage times (ms per stage name) and flags."""
        self.frames += 1
        for name, ms in stage_ms.items():
            q = self._ms.get(name)
            if q is None:
                q = self._ms[name] = collections.deque(maxlen=self.window)
            q.append(float(ms))
        for f in flags:
            self.flag_kinds[getattr(f, "kind", None) or str(f).split(":", 1)[0]] += 1

    def add_result(self, result) -> None:
        """A :class:`~teleview.views.pipeline_io.ViewResult`'s stage times and flags."""
        self.add(result.stage_ms, result.flags)

    def times(self, name: str) -> np.ndarray:
        """Stage ``name``'s times (ms) in the order added."""
        return np.asarray(self._ms.get(name, ()), dtype=np.float64)

    def _each(self, fn) -> dict[str, float]:
        return {name: float(fn(np.asarray(q, dtype=np.float64))) for name, q in self._ms.items() if q}

    def median_ms(self) -> dict[str, float]:
        return self._each(np.median)

    def mean_ms(self) -> dict[str, float]:
        return self._each(np.mean)

    def percentile_ms(self, q: float) -> dict[str, float]:
        return self._each(lambda a: np.percentile(a, q))
