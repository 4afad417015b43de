"""Run a ``nogil`` numba kernel over bands of its work in a few threads, with a result equal to one serial call."""

from __future__ import annotations

import threading
from concurrent.futures import ThreadPoolExecutor

__all__ = ["run_in_bands"]

#: each calling thread has its own band workers: they start from it (its scheduling priority), and one
#: caller's bands never queue behind another's
_LOCAL = threading.local()


def _bands(n: int, parts: int) -> list[tuple[int, int]]:
    edges = [n * i // parts for i in range(parts + 1)]
    return list(zip(edges[:-1], edges[1:], strict=True))


def run_in_bands(kernel, n: int, threads: int, work: int, min_work: int, *args) -> list:
    """``kernel(*args, lo, hi)`` over ``threads`` bands of ``range(n)`` (rows, or items of a list), the first in
    this thread, or one call when ``work`` (pixels, items) is below ``min_work``. The kernel must release the GIL
    and write only its own band, so the result equals ``kernel(*args, 0, n)``. Returns each call's result in
    band order."""
    parts = max(1, min(int(threads), n)) if work >= min_work else 1
    if parts == 1:
        return [kernel(*args, 0, n)]
    pool = getattr(_LOCAL, "pool", None)
    if pool is None or pool._max_workers < parts - 1:
        if pool is not None:
            pool.shutdown(wait=False)
        pool = _LOCAL.pool = ThreadPoolExecutor(parts - 1, thread_name_prefix="teleview-bands")
    bands = _bands(n, parts)
    futures = [pool.submit(kernel, *args, lo, hi) for lo, hi in bands[1:]]
    first = kernel(*args, *bands[0])
    return [first] + [f.result() for f in futures]
