"""The one pull interface every source speaks.

A source owns a :class:`~teleview.rig.Rig` and hands out frames and scans in capture-time order, one per
``read()`` call, ``None`` at the end of a finite source. Live sources block until the next sample arrives; a
``timeout_s`` bounds the wait (``None`` then means nothing arrived yet, check ``finished``).
"""

from __future__ import annotations

import abc
import time
from collections.abc import Callable, Iterator

from teleview.rig import Rig

from .types import Frame, Scan, StreamInfo

__all__ = ["Source", "Sample", "Pacer"]

Sample = Frame | Scan


class Pacer:
    """Replay at ``speed`` times real time: :meth:`wait` sleeps until a sample of capture time ``t_ns`` is due,
    counted from the first sample it was given (wall clock, ``time.perf_counter``)."""

    def __init__(self, speed: float = 1.0):
        self.speed = float(speed)
        self._origin: tuple[float, int] | None = None

    def wait(self, t_ns: int) -> None:
        now = time.perf_counter()
        if self._origin is None:
            self._origin = (now, t_ns)
            return
        wall0, t0 = self._origin
        due = wall0 + (t_ns - t0) / 1e9 / self.speed
        if due > now:
            time.sleep(due - now)


class Source(abc.ABC):
    """Base of all sources: ``read()`` the next sample, iterate, or use as a context manager."""

    rig: Rig
    #: True once a finite source has delivered its last sample
    finished: bool = False

    @abc.abstractmethod
    def read(self, timeout_s: float | None = None) -> Sample | None:
        """The next frame or scan in capture-time order, or ``None`` at the end (or on timeout for live sources)."""

    def streams(self) -> list[StreamInfo]:
        """The streams this source delivers, with their nominal rates (from the rig by default)."""
        out = [StreamInfo(name, "camera", spec.rate_hz) for name, spec in self.rig.cameras.items()]
        out += [StreamInfo(name, "lidar", spec.rate_hz) for name, spec in self.rig.lidars.items()]
        return out

    def close(self) -> None:  # noqa: B027 - optional hook
        """Release files, devices and pipelines. Safe to call twice."""

    def samples(
        self,
        *,
        max_samples: int | None = None,
        duration_s: float | None = None,
        should_stop: Callable[[], bool] | None = None,
        read_timeout_s: float = 1.0,
    ) -> Iterator[Sample]:
        """The samples in capture-time order until the source ends, ``max_samples`` (frames and scans together)
        have been given, a sample comes ``duration_s`` or more of capture time after the first (not given), or
        ``should_stop()`` (asked before each read, at least every ``read_timeout_s``) says so."""
        taken, first_ns = 0, None
        while max_samples is None or taken < max_samples:
            if should_stop is not None and should_stop():
                return
            sample = self.read(timeout_s=read_timeout_s)
            if sample is None:
                if self.finished:
                    return
                continue
            if (
                duration_s is not None
                and first_ns is not None
                and sample.capture_ns - first_ns >= duration_s * 1e9
            ):
                return
            first_ns = sample.capture_ns if first_ns is None else first_ns
            taken += 1
            yield sample

    def __iter__(self) -> Iterator[Sample]:
        while True:
            sample = self.read()
            if sample is None:
                if self.finished:
                    return
                continue
            yield sample

    def __enter__(self):
        return self

    def __exit__(self, *exc) -> None:
        self.close()
