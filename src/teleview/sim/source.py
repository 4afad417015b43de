"""SimSource: the simulated rig as a :class:`teleview.sensors.Source` (frames and scans in capture-time order)."""

from __future__ import annotations

import heapq
import time

import numpy as np

from teleview.sensors import Sample, Source, StreamInfo

from .config import SimConfig
from .drift import MineDrift

__all__ = ["SimSource"]


class SimSource(Source):
    """Frames of every camera and scans of the lidar of a :class:`MineDrift`, ordered by ``capture_ns``.

    ``duration_s``: stop after this much rig time (``None``: run forever). ``realtime``: pace delivery to the wall
    clock (a sample is handed out once its capture time has passed since the first ``read``). Ties in capture time
    go cameras first (in config order), then the lidar. ``drift`` reuses an already built MineDrift.
    """

    def __init__(
        self,
        cfg: SimConfig | None = None,
        duration_s: float | None = None,
        realtime: bool = False,
        *,
        drift: MineDrift | None = None,
    ):
        if duration_s is not None and not duration_s >= 0:
            raise ValueError(f"SimSource: duration_s must be >= 0 seconds or None, got {duration_s!r}")
        self.drift = drift if drift is not None else MineDrift(cfg)
        self.cfg = self.drift.cfg
        self.rig = self.drift.rig
        self.duration_s = duration_s
        self.realtime = bool(realtime)
        self.finished = False
        self._end_ns = None if duration_s is None else round(duration_s * 1e9)
        #: a driving machine reaches the drift's walls or end (rig ns; None: it never does): the source ends a
        #: lidar sweep before
        leaves = self.drift.leaves_drift_ns()
        self.drive_ends_ns = None if leaves is None else max(0, leaves - 200_000_000)
        if self.drive_ends_ns is not None:
            self._end_ns = min(
                self.drive_ends_ns, self._end_ns if self._end_ns is not None else self.drive_ends_ns
            )
        self._heap: list[tuple[int, int, int]] = []  # (capture_ns, stream order, seq)
        self._streams: list[tuple[str, str]] = [(c.name, "camera") for c in self.cfg.cameras]
        if self.cfg.lidar is not None:
            self._streams.append((self.cfg.lidar.name, "lidar"))
        for k in range(len(self._streams)):
            self._push(k, 0)
        self._t0_wall: float | None = None
        #: (rig ns, wall time) of the instant being delivered (real time)
        self._instant: tuple[int, float] | None = None
        self._t0_ns = min((h[0] for h in self._heap), default=0)
        self.delivered = {name: 0 for name, _ in self._streams}
        #: real time: Unix-epoch ns minus rig ns (a sample captured at rig time t is due at t + this); None before
        #: the first read and when not real time
        self.wall_from_rig_ns: int | None = None
        #: samples a real-time run skipped because the next sample of the same stream was already due
        self.skipped = {name: 0 for name, _ in self._streams}

    #: the rate of the driving machine's pose stream (its navigation's poses, exact here), Hz
    POSE_RATE_HZ = 100.0

    @property
    def pose_stream(self) -> str | None:
        """What the source's pose stream is ('sim truth' while the machine drives), None when it has none."""
        return "sim truth" if self.cfg.drive is not None else None

    def poses_between(self, t0_ns: int, t1_ns: int):
        """The pose stream's samples in (t0_ns, t1_ns] (every 1 / POSE_RATE_HZ s, and one at t1_ns): a
        :class:`~teleview.motion.Trajectory` of ``world_from_rig``, or None when none falls there."""
        step = round(1e9 / self.POSE_RATE_HZ)
        t0, t1 = int(t0_ns), int(t1_ns)
        if t1 <= t0:
            return None
        grid = np.arange((t0 // step + 1) * step, t1, step, dtype=np.int64)
        return self.drift.pose_trajectory(np.append(grid, t1))

    def _time_ns(self, k: int, seq: int) -> int:
        name, kind = self._streams[k]
        return self.drift.frame_time_ns(name, seq) if kind == "camera" else self.drift.scan_time_ns(seq)

    def _push(self, k: int, seq: int) -> None:
        t = self._time_ns(k, seq)
        if self._end_ns is None or t < self._end_ns:
            heapq.heappush(self._heap, (t, k, seq))

    def _sample_is_stale(self, k: int, seq: int, now: float) -> bool:
        next_due = self._t0_wall + (self._time_ns(k, seq + 1) - self._t0_ns) * 1e-9
        return now >= next_due

    def streams(self) -> list[StreamInfo]:
        out = []
        for c in self.cfg.cameras:
            extra = {"width": c.width, "height": c.height, "sync_offset_ns": c.sync_offset_ns}
            out.append(StreamInfo(c.name, "camera", c.rate_hz, extra))
        if self.cfg.lidar is not None:
            lc = self.cfg.lidar
            extra = {"beams": lc.beams, "columns": lc.columns, "sync_offset_ns": lc.sync_offset_ns}
            out.append(StreamInfo(lc.name, "lidar", lc.rate_hz, extra))
        return out

    def read(self, timeout_s: float | None = None) -> Sample | None:
        while True:
            if not self._heap:
                self.finished = True
                return None
            t_ns, k, seq = self._heap[0]
            if self.realtime:
                now = time.monotonic()
                if self._t0_wall is None:
                    self._t0_wall = now
                    self.wall_from_rig_ns = time.time_ns() - self._t0_ns
                due = self._t0_wall + (t_ns - self._t0_ns) * 1e-9
                wait = due - now
                if wait > 0:
                    if timeout_s is not None and wait > timeout_s:
                        time.sleep(max(0.0, timeout_s))
                        return None
                    time.sleep(wait)
            heapq.heappop(self._heap)
            self._push(k, seq + 1)
            name, kind = self._streams[k]
            if self.realtime:
                # the samples of one instant are judged at the wall time the first of them is taken: a sim that
                # renders them one after another must not skip the later streams' samples and keep the first's
                if self._instant is None or self._instant[0] != t_ns:
                    self._instant = (t_ns, time.monotonic())
                if self._sample_is_stale(k, seq, self._instant[1]):
                    # like a real sensor, a real-time sim that falls behind skips samples rather than lag further
                    self.skipped[name] += 1
                    continue
            self.delivered[name] += 1
            if kind == "camera":
                return self.drift.camera_frame(name, seq)
            return self.drift.lidar_scan(seq)
