"""Process-wide memory tuning for the frame loops."""

from __future__ import annotations

__all__ = ["tune_allocator"]


def tune_allocator() -> bool:
    """Keep freed memory in the process (glibc ``mallopt``): per-frame image buffers then stop paying page faults.

    Process-wide, so it is the application's choice (the demo and the benchmark call it); returns False where
    glibc is not there.
    """
    import ctypes

    try:
        libc = ctypes.CDLL("libc.so.6")
    except OSError:
        return False
    m_trim_threshold, m_mmap_threshold = -1, -3
    ok = libc.mallopt(m_mmap_threshold, 512 * 1024 * 1024) == 1
    return libc.mallopt(m_trim_threshold, 1024 * 1024 * 1024) == 1 and ok
