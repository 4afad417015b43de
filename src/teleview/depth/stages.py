"""How the depth and view stages run: a stage that raises is counted and flagged, never raised (a live pipeline
never dies of one bad input), and several jobs of one stage run side by side in a few threads."""

from __future__ import annotations

import threading
import time
from concurrent.futures import ThreadPoolExecutor
from contextlib import contextmanager

__all__ = ["StageRunner", "elapsed_ms", "timed"]


def elapsed_ms(t0: float) -> float:
    """Milliseconds since ``t0`` (a :func:`time.perf_counter` reading)."""
    return (time.perf_counter() - t0) * 1e3


def _capture(fn, *args):
    """(True, fn(*args)) or (False, the exception it raised)."""
    try:
        return True, fn(*args)
    except Exception as exc:  # reported by the caller as a stage failure
        return False, exc


class StageRunner:
    """Runs the stages of one pipeline. ``errors``: stage name -> how many times it failed; a failure also adds
    ``"<stage>_failed: <Type>: <message>"`` to the caller's flags. ``threads``: the jobs of one stage
    (:meth:`many`) run in this many threads (1: one after another); the kernels release the GIL."""

    def __init__(self, threads: int = 2):
        self.threads = int(threads)
        self.errors: dict[str, int] = {}
        self._pool: ThreadPoolExecutor | None = None
        self._lock = threading.Lock()

    def _failed(self, name: str, flags: list[str], exc: BaseException) -> None:
        with self._lock:
            self.errors[name] = self.errors.get(name, 0) + 1
        flags.append(f"{name}_failed: {type(exc).__name__}: {exc}")

    def one(self, name: str, flags: list[str], fn, *args, **kwargs):
        """``fn(*args, **kwargs)``, or None when it raised (counted and flagged)."""
        try:
            return fn(*args, **kwargs)
        except Exception as exc:  # the live loop never dies of one bad input: count it, flag it, go on
            self._failed(name, flags, exc)
            return None

    def many(self, name: str, flags: list[str], jobs: dict) -> dict:
        """Run ``jobs`` (key -> (fn, args)) as one stage, in parallel threads when there are several; a job that
        raises is counted and flagged and left out of the result, as is one that returns None."""
        if len(jobs) > 1 and self.threads > 1:
            if self._pool is None:
                self._pool = ThreadPoolExecutor(self.threads, thread_name_prefix="teleview-views")
            futures = {k: self._pool.submit(_capture, fn, *args) for k, (fn, args) in jobs.items()}
            done = {k: f.result() for k, f in futures.items()}
        else:
            done = {k: _capture(fn, *args) for k, (fn, args) in jobs.items()}
        out = {}
        for k, (ok, value) in done.items():
            if not ok:
                self._failed(name, flags, value)
            elif value is not None:
                out[k] = value
        return out


@contextmanager
def timed(stage_ms: dict[str, float], name: str):
    """Add the time the ``with`` block takes (ms) to ``stage_ms[name]``."""
    t0 = time.perf_counter()
    try:
        yield
    finally:
        stage_ms[name] = stage_ms.get(name, 0.0) + elapsed_ms(t0)
