"""Capture-time logs to per-pair synchronisation errors: KITTI raw timestamp folders and teleview MCAP files.

KITTI raw (``<drive>_sync/``): each sensor folder holds ``timestamps.txt`` with one line per frame,
``YYYY-MM-DD HH:MM:SS.fffffffff`` (local clock, nanosecond digits). Streams read from a drive folder:
``image_00`` .. ``image_03`` (cameras), ``velodyne_points`` (``timestamps.txt``: when the spinning lidar faced
forward and triggered the cameras; ``timestamps_start.txt`` / ``timestamps_end.txt``: the sweep's start and end,
read as ``velodyne_points_start`` / ``velodyne_points_end``) and ``oxts``. Frame ``n`` of every stream is the
same synchronised frame, so streams must have equal lengths and pairs are matched by index.

teleview MCAP recordings (:mod:`teleview.sensors.mcap_io`): every frame's log time is its capture time (ns, rig
clock). Frames are matched to the nearest frame of the other sensor within half the first sensor's median frame
period (cameras drop frames, so counts may differ).

A pair's sync error is ``t_second - t_first`` per matched frame (ns); :class:`PairSyncError` summarises it.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.sensors import SensorDataError, kitti

__all__ = [
    "TimestampError",
    "PairSyncError",
    "parse_kitti_timestamp",
    "read_kitti_timestamps",
    "read_kitti_timestamp_folder",
    "read_mcap_capture_times",
    "pair_sync_errors",
]

#: KITTI raw sensor folders and the timestamp files read from them, by stream name
KITTI_STREAMS = {
    "image_00": "image_00/timestamps.txt",
    "image_01": "image_01/timestamps.txt",
    "image_02": "image_02/timestamps.txt",
    "image_03": "image_03/timestamps.txt",
    "velodyne_points": "velodyne_points/timestamps.txt",
    "velodyne_points_start": "velodyne_points/timestamps_start.txt",
    "velodyne_points_end": "velodyne_points/timestamps_end.txt",
    "oxts": "oxts/timestamps.txt",
}


class TimestampError(SensorDataError):
    """A timestamp log is malformed (the message names the file and line)."""


@dataclass(frozen=True)
class PairSyncError:
    """Sync error of stream ``second`` relative to ``first`` over matched frames (ns, ``second - first``)."""

    first: str
    second: str
    errors_ns: np.ndarray = field(repr=False)
    unmatched: int = 0

    @property
    def frames(self) -> int:
        return int(self.errors_ns.size)

    def _ms(self, x) -> float:
        return float(x) / 1e6

    @property
    def mean_ms(self) -> float:
        return self._ms(np.mean(self.errors_ns)) if self.frames else float("nan")

    @property
    def std_ms(self) -> float:
        return self._ms(np.std(self.errors_ns, ddof=1)) if self.frames > 1 else float("nan")

    @property
    def mean_abs_ms(self) -> float:
        return self._ms(np.mean(np.abs(self.errors_ns))) if self.frames else float("nan")

    @property
    def median_abs_ms(self) -> float:
        return self._ms(np.median(np.abs(self.errors_ns))) if self.frames else float("nan")

    def percentile_abs_ms(self, q: float) -> float:
        return self._ms(np.percentile(np.abs(self.errors_ns), q)) if self.frames else float("nan")

    @property
    def max_abs_ms(self) -> float:
        return self._ms(np.max(np.abs(self.errors_ns))) if self.frames else float("nan")

    def summary(self) -> dict:
        return {
            "first": self.first,
            "second": self.second,
            "frames": self.frames,
            "unmatched": self.unmatched,
            "mean_ms": self.mean_ms,
            "std_ms": self.std_ms,
            "mean_abs_ms": self.mean_abs_ms,
            "median_abs_ms": self.median_abs_ms,
            "p95_abs_ms": self.percentile_abs_ms(95),
            "max_abs_ms": self.max_abs_ms,
        }


def parse_kitti_timestamp(text: str, where: str = "<string>") -> int:
    """``'YYYY-MM-DD HH:MM:SS.fffffffff'`` to integer ns since 1970 (the clock's own zone, read as UTC); the one
    parser, :func:`teleview.sensors.kitti.parse_kitti_timestamp`, with its errors as :class:`TimestampError`."""
    try:
        return kitti.parse_kitti_timestamp(text, where)
    except SensorDataError as exc:
        raise TimestampError(str(exc)) from None


def read_kitti_timestamps(path: str | Path) -> np.ndarray:
    """One KITTI ``timestamps*.txt``: (N,) int64 ns, strictly increasing (else a :class:`TimestampError`)."""
    try:
        return kitti.read_kitti_timestamps(path, strictly_increasing=True)
    except SensorDataError as exc:
        raise TimestampError(str(exc)) from None


def read_kitti_timestamp_folder(
    folder: str | Path, streams: list[str] | None = None
) -> dict[str, np.ndarray]:
    """The timestamp streams of a KITTI raw drive folder (see ``KITTI_STREAMS``), present ones only.

    All streams must have the same number of frames (frame n of each is the same synchronised frame).
    """
    root = Path(folder)
    if not root.is_dir():
        raise TimestampError(
            f"{root}: not a folder (expected a KITTI raw drive folder with image_00/timestamps.txt)"
        )
    wanted = streams or list(KITTI_STREAMS)
    unknown = [s for s in wanted if s not in KITTI_STREAMS]
    if unknown:
        raise TimestampError(f"unknown KITTI stream(s) {unknown}; known: {list(KITTI_STREAMS)}")
    out = {}
    for name in wanted:
        p = root / KITTI_STREAMS[name]
        if p.is_file():
            out[name] = read_kitti_timestamps(p)
        elif streams is not None:
            raise TimestampError(f"{p}: missing (stream {name!r} was asked for)")
    if len(out) < 2:
        raise TimestampError(
            f"{root}: found {len(out)} timestamp stream(s) ({list(out)}); need at least two of "
            f"{[KITTI_STREAMS[s] for s in wanted]}"
        )
    lengths = {k: len(v) for k, v in out.items()}
    if len(set(lengths.values())) != 1:
        first = next(iter(lengths))
        bad = {k: n for k, n in lengths.items() if n != lengths[first]}
        raise TimestampError(
            f"{root}: timestamp files of unequal length: {KITTI_STREAMS[first]} has {lengths[first]} lines but "
            + ", ".join(f"{KITTI_STREAMS[k]} has {n}" for k, n in bad.items())
            + "; KITTI synchronised streams must have one line per frame each"
        )
    return out


def read_mcap_capture_times(path: str | Path) -> tuple[dict[str, np.ndarray], object]:
    """Capture times (ns, rig clock) of every camera and lidar in a teleview MCAP recording, and its rig."""
    from teleview.sensors.mcap_io import McapSource

    times: dict[str, list[int]] = {}
    src = McapSource(path)
    try:
        while True:
            sample = src.read()
            if sample is None:
                break
            times.setdefault(sample.sensor, []).append(int(sample.capture_ns))
        rig = src.rig
    finally:
        src.close()
    if len(times) < 2:
        raise TimestampError(f"{path}: recording has {len(times)} sensor stream(s) {list(times)}; need two")
    return {k: np.sort(np.asarray(v, dtype=np.int64)) for k, v in times.items()}, rig


def _nearest(first: np.ndarray, second: np.ndarray) -> tuple[np.ndarray, int]:
    """Match each time of ``first`` to the nearest of ``second`` within half ``first``'s median period."""
    if len(first) < 2:
        window = np.inf
    else:
        window = float(np.median(np.diff(first))) / 2
    idx = np.searchsorted(second, first)
    lo = np.clip(idx - 1, 0, len(second) - 1)
    hi = np.clip(idx, 0, len(second) - 1)
    pick = np.where(np.abs(second[lo] - first) <= np.abs(second[hi] - first), lo, hi)
    err = second[pick] - first
    ok = np.abs(err) <= window
    return err[ok], int(np.count_nonzero(~ok))


def pair_sync_errors(
    streams: Mapping[str, np.ndarray], *, match: str = "index", pairs: list[tuple[str, str]] | None = None
) -> list[PairSyncError]:
    """Sync error of every pair of streams (in the mapping's order), or of ``pairs``.

    ``match='index'``: frame n with frame n (equal lengths required); ``match='nearest'``: nearest in time.
    """
    if match not in ("index", "nearest"):
        raise ValueError(f"match must be 'index' or 'nearest', got {match!r}")
    names = list(streams)
    if pairs is None:
        pairs = [(names[i], names[j]) for i in range(len(names)) for j in range(i + 1, len(names))]
    out = []
    for a, b in pairs:
        for n in (a, b):
            if n not in streams:
                raise TimestampError(f"no stream {n!r}; streams are {names}")
        ta, tb = np.asarray(streams[a], np.int64), np.asarray(streams[b], np.int64)
        if match == "index":
            if len(ta) != len(tb):
                raise TimestampError(
                    f"streams {a!r} ({len(ta)} frames) and {b!r} ({len(tb)} frames) have unequal length; "
                    "index matching needs one timestamp per frame in each"
                )
            out.append(PairSyncError(a, b, tb - ta))
        else:
            err, unmatched = _nearest(ta, tb)
            out.append(PairSyncError(a, b, err, unmatched))
    return out
