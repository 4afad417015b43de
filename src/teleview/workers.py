"""A worker thread for the newest item only: live work (a scan's depth, a scan's AR placement) that must never
hold up the frames, and that has no use for an item once a newer one is there.

    worker = LatestWorker(fn, "teleview-scan", nice=10)
    worker.submit(item)        # a newer item replaces one still waiting (counted in ``skipped``)
    worker.wait_idle(5.0)      # until every item given so far is done (tests, lossless runs)
    worker.close()

``fn`` runs on the worker's thread, one item at a time; an item that raises is counted (``errors``) and logged,
and the worker goes on. ``nice``: the thread's scheduling priority is lowered by this much (Linux: a thread's own
nice value, inherited by the threads it starts), so the work yields the CPU to the frames.
"""

from __future__ import annotations

import logging
import os
import threading
from collections.abc import Callable
from typing import Any

__all__ = ["LatestWorker"]

log = logging.getLogger(__name__)


class LatestWorker:
    def __init__(self, fn: Callable[[Any], None], name: str, nice: int = 0):
        self.fn, self.name, self.nice = fn, name, int(nice)
        #: items replaced by a newer one before the worker got to them; items whose work raised
        self.skipped = 0
        self.errors = 0
        self._cv = threading.Condition()
        self._pending: list = []  # at most one item (a list, so that None can be an item)
        self._busy = False
        self._closing = False
        self._thread = threading.Thread(target=self._loop, name=name, daemon=True)
        self._thread.start()

    def submit(self, item: Any) -> None:
        with self._cv:
            if self._pending:
                self.skipped += 1
            self._pending = [item]
            self._cv.notify_all()

    def _loop(self) -> None:
        if self.nice:
            try:
                os.setpriority(
                    os.PRIO_PROCESS, threading.get_native_id(), os.getpriority(os.PRIO_PROCESS, 0) + self.nice
                )
            except (AttributeError, OSError):
                pass
        while True:
            with self._cv:
                while not self._pending and not self._closing:
                    self._cv.wait()
                if self._closing:
                    return
                (item,), self._pending = self._pending, []
                self._busy = True
            try:
                self.fn(item)
            except Exception:  # one bad item never stops the worker
                self.errors += 1
                log.exception("%s: work failed", self.name)
            finally:
                with self._cv:
                    self._busy = False
                    self._cv.notify_all()

    def wait_idle(self, timeout_s: float = 30.0) -> bool:
        """Block until the worker has done every item given so far; False on timeout."""
        with self._cv:
            return self._cv.wait_for(lambda: not self._pending and not self._busy, timeout_s)

    def close(self, timeout_s: float = 10.0) -> None:
        """Stop after the item in hand (one still waiting is dropped)."""
        with self._cv:
            self._closing = True
            self._cv.notify_all()
        self._thread.join(timeout=timeout_s)
