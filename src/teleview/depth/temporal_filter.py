"""Per-ray temporal lidar filter: less static oscillation, intermittent drop-outs filled, no added latency.

Each ray (beam, column) keeps a running estimate of its range. A new return close to the estimate is averaged in
(a cumulative mean over at most ``max_count`` returns, so a static surface converges to its mean); a return far
from it (more than ``jump_m``, a moving object entering or leaving the ray) or a run of
``trend_scans`` returns all on one side of it (a surface moving slowly along the ray) resets the ray to the new
return, so moving objects are followed without lag. A ray that returned in one of the last ``hold_scans`` scans but
not in this one is filled with its estimate (flagged). Every output point is produced from the scan it belongs to,
so the filter adds no delay: it can run on a whole scan or on each packet of columns as it arrives.

Ranges are metres along the ray from the lidar origin; points stay in the lidar frame (x forward, y left, z up).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
from numba import njit

from teleview.rig import LidarSpec
from teleview.sensors import Scan

__all__ = [
    "TemporalFilterConfig",
    "TemporalFilter",
    "FilteredScan",
    "ray_indices",
    "range_image",
    "oscillation_amplitude",
]


@dataclass(frozen=True)
class TemporalFilterConfig:
    """Thresholds in metres of range.

    ``jump_m``: a return this far from the estimate resets the ray (motion); ``gate_m``: returns beyond it on one
    side for ``trend_scans`` scans in a row reset it too (slow motion along the ray). Both sit above the lidar's
    static oscillation (about +-0.05 m for an OS1-class sensor) and below what a walking person moves per scan.
    ``max_count``: the longest cumulative mean; ``hold_scans``: how long a drop-out is filled.
    """

    jump_m: float = 0.12
    gate_m: float = 0.06
    trend_scans: int = 2
    max_count: int = 64
    hold_scans: int = 4
    #: returns a ray needs before its estimate is used to fill a drop-out
    min_count_to_fill: int = 3


@dataclass(frozen=True, eq=False)
class FilteredScan:
    """The filtered scan (same lidar, seq and capture time) and what the filter did.

    ``filled`` (N,) bool marks the points that fill drop-outs (appended after the measured ones); ``n_invalid``
    counts dropped non-finite or zero-range points, ``n_unindexed`` points without a valid (beam, column) passed
    through unfiltered, ``n_reset`` rays reset by a jump or a trend (motion), ``n_filled`` filled drop-outs.
    """

    scan: Scan
    filled: np.ndarray
    n_invalid: int
    n_unindexed: int
    n_reset: int
    n_filled: int


def ray_indices(
    scan: Scan, beams: int, columns: int, vertical_fov_deg: tuple[float, float] | None = None
) -> tuple[np.ndarray, np.ndarray]:
    """(beam, column) int32 per point: the scan's own indices, else from the point's azimuth and elevation.

    Azimuth columns count counter-clockwise from the lidar's x axis; elevation bins need ``vertical_fov_deg``
    (lowest, highest beam). Points that cannot be indexed get -1.
    """
    n = len(scan)
    if scan.beam is not None and scan.column is not None:
        return scan.beam.astype(np.int32), scan.column.astype(np.int32)
    p = scan.points.astype(np.float64)
    with np.errstate(invalid="ignore", divide="ignore"):
        az = np.arctan2(p[:, 1], p[:, 0]) % (2 * math.pi)
        col = np.floor(az / (2 * math.pi) * columns).astype(np.int64) if n else np.zeros(0, np.int64)
        col = np.where(np.isfinite(az), col % columns, -1)
        beam = np.full(n, -1, np.int64)
        if scan.beam is not None:
            beam = scan.beam.astype(np.int64)
        elif vertical_fov_deg is not None and beams > 1:
            el = np.degrees(np.arctan2(p[:, 2], np.hypot(p[:, 0], p[:, 1])))
            lo, hi = vertical_fov_deg
            b = np.rint((el - lo) / (hi - lo) * (beams - 1))
            beam = np.where(np.isfinite(b), b, -1).astype(np.int64)
    if scan.column is not None:
        col = scan.column.astype(np.int64)
    return beam.astype(np.int32), col.astype(np.int32)


def range_image(scan: Scan, beams: int, columns: int, vertical_fov_deg=None) -> np.ndarray:
    """(beams, columns) float64 range in metres per ray, NaN where the ray has no return."""
    out = np.full((beams, columns), np.nan)
    b, c = ray_indices(scan, beams, columns, vertical_fov_deg)
    r = np.linalg.norm(scan.points.astype(np.float64), axis=1)
    ok = (b >= 0) & (b < beams) & (c >= 0) & (c < columns) & np.isfinite(r) & (r > 0)
    out[b[ok], c[ok]] = r[ok]
    return out


def oscillation_amplitude(ranges: np.ndarray, include_missing: bool = False) -> dict[str, float]:
    """The oscillation metric on a motionless sequence: per-ray peak-to-peak range over the scans (metres).

    ``ranges`` (T, ...) per scan and ray, NaN where missing. A ray's amplitude is max - min over the scans it
    returned in. Excluding missing points, only rays that returned in every scan are counted; including them,
    every ray that returned at least once (a ray with drop-outs counts with the returns it has). The thesis
    (Paper VI, Table 5.1) reports the same two views but does not define them further; this is teleview's reading.
    Returns average, minimum, median, maximum, the ray count and the share of (scan, ray) samples missing among
    rays that returned at least once.
    """
    r = np.asarray(ranges, dtype=np.float64).reshape(ranges.shape[0], -1)
    finite = np.isfinite(r)
    seen = finite.any(axis=0)
    missing_share = float((~finite[:, seen]).mean()) if seen.any() else float("nan")
    keep = seen if include_missing else finite.all(axis=0)
    r = r[:, keep]
    if r.shape[1] == 0:
        nan = float("nan")
        return {
            "average": nan,
            "minimum": nan,
            "median": nan,
            "maximum": nan,
            "rays": 0,
            "missing_share": missing_share,
        }
    amp = np.nanmax(r, axis=0) - np.nanmin(r, axis=0)
    return {
        "average": float(np.mean(amp)),
        "minimum": float(np.min(amp)),
        "median": float(np.median(amp)),
        "maximum": float(np.max(amp)),
        "rays": int(amp.size),
        "missing_share": missing_share,
    }


@njit(cache=True)
def _update(
    beam,
    col,
    rng,
    est,
    count,
    last_seen,
    trend,
    scan_idx,
    jump,
    gate,
    trend_scans,
    max_count,
    hold,
    out,
    seen_now,
):
    resets = 0
    for i in range(rng.shape[0]):
        b = beam[i]
        c = col[i]
        r = rng[i]
        stale = count[b, c] == 0 or scan_idx - last_seen[b, c] > hold + 1
        if stale:
            est[b, c] = r
            count[b, c] = 1
            trend[b, c] = 0
        else:
            d = r - est[b, c]
            if abs(d) > jump:
                est[b, c] = r
                count[b, c] = 1
                trend[b, c] = 0
                resets += 1
            else:
                if d > gate:
                    trend[b, c] = trend[b, c] + 1 if trend[b, c] > 0 else 1
                elif d < -gate:
                    trend[b, c] = trend[b, c] - 1 if trend[b, c] < 0 else -1
                else:
                    trend[b, c] = 0
                if abs(trend[b, c]) >= trend_scans:
                    est[b, c] = r
                    count[b, c] = 1
                    trend[b, c] = 0
                    resets += 1
                else:
                    n = min(count[b, c] + 1, max_count)
                    count[b, c] = n
                    est[b, c] += d / n
        last_seen[b, c] = scan_idx
        seen_now[b, c] = True
        out[i] = est[b, c]
    return resets


@njit(cache=True, nogil=True)
def _filter_scan(
    points,
    beam,
    col,
    time_ns,
    intensity,
    capture_ns,
    est,
    count,
    last_seen,
    trend,
    dirs,
    times,
    captures,
    intens,
    scan_idx,
    jump,
    gate,
    trend_scans,
    max_count,
    hold,
    min_fill,
    packet_limit,
):
    """One scan (or packet) through the filter in one pass, state updated in place: the same arithmetic, order and
    output as :meth:`TemporalFilter.update_reference` (its NumPy form, the oracle of the tests).

    Returns (points (M, 3) float32, time_ns, intensity, beam, column, number of filled points at the end,
    invalid, unindexed, resets). The state arrays are (columns, beams)."""
    n = points.shape[0]
    nc, nb = est.shape
    rng = np.empty(n)
    kind = np.zeros(n, np.int8)  # 0 invalid, 1 indexed, 2 good but not indexed (passed through)
    n_idx = 0
    n_pass = 0
    for i in range(n):
        x = np.float64(points[i, 0])
        y = np.float64(points[i, 1])
        z = np.float64(points[i, 2])
        r = np.sqrt(x * x + y * y + z * z)
        rng[i] = r
        if np.isfinite(r) and r > 1e-6:
            if beam[i] >= 0 and beam[i] < nb and col[i] >= 0 and col[i] < nc:
                kind[i] = 1
                n_idx += 1
            else:
                kind[i] = 2
                n_pass += 1
    ii = np.empty(n_idx, np.int64)
    bb = np.empty(n_idx, np.int64)
    cc = np.empty(n_idx, np.int64)
    rr = np.empty(n_idx)
    j = 0
    for i in range(n):
        if kind[i] == 1:
            ii[j] = i
            bb[j] = beam[i]
            cc[j] = col[i]
            rr[j] = rng[i]
            j += 1
    out_rng = np.zeros(n_idx)
    seen_now = np.zeros((nc, nb), np.bool_)
    resets = _update(  # (beam, column) arguments swapped for the (columns, beams) arrays
        cc,
        bb,
        rr,
        est,
        count,
        last_seen,
        trend,
        scan_idx,
        jump,
        gate,
        trend_scans,
        max_count,
        hold,
        out_rng,
        seen_now,
    )
    for j in range(n_idx):
        i = ii[j]
        b = bb[j]
        c = cc[j]
        for k in range(3):
            dirs[c, b, k] = np.float32(np.float64(points[i, k]) / rr[j])
        times[c, b] = time_ns[i]
        captures[c, b] = capture_ns
        intens[c, b] = intensity[i]
    # drop-outs: rays seen recently (and, for a packet of columns, inside its columns) but not now
    cols = np.ones(nc, np.bool_)
    if n > 0 and n < packet_limit:
        cols[:] = False
        for i in range(n):
            if col[i] >= 0 and col[i] < nc:
                cols[col[i]] = True
    n_fill = 0
    cand = np.zeros((nb, nc), np.bool_)
    for c in range(nc):
        if not cols[c]:
            continue
        for b in range(nb):
            age = scan_idx - last_seen[c, b]
            if not seen_now[c, b] and age >= 1 and age <= hold and count[c, b] >= min_fill:
                cand[b, c] = True
                n_fill += 1
    m = n_idx + n_pass + n_fill
    pts = np.empty((m, 3), np.float32)
    t_out = np.empty(m, np.int64)
    i_out = np.empty(m, np.float32)
    b_out = np.empty(m, np.int16)
    c_out = np.empty(m, np.int16)
    for j in range(n_idx):
        i = ii[j]
        for k in range(3):
            pts[j, k] = np.float32((np.float64(points[i, k]) / rr[j]) * out_rng[j])
        t_out[j] = time_ns[i]
        i_out[j] = intensity[i]
        b_out[j] = beam[i]
        c_out[j] = col[i]
    j = n_idx
    for i in range(n):
        if kind[i] == 2:
            for k in range(3):
                pts[j, k] = points[i, k]
            t_out[j] = time_ns[i]
            i_out[j] = intensity[i]
            b_out[j] = beam[i]
            c_out[j] = col[i]
            j += 1
    for b in range(nb):  # filled rays in (beam, column) order, as np.nonzero gives them
        for c in range(nc):
            if cand[b, c]:
                for k in range(3):
                    pts[j, k] = np.float32(dirs[c, b, k] * est[c, b])
                t_out[j] = times[c, b] + (capture_ns - captures[c, b])
                i_out[j] = intens[c, b]
                b_out[j] = b
                c_out[j] = c
                j += 1
    n_invalid = n - n_idx - n_pass
    return pts, t_out, i_out, b_out, c_out, n_fill, n_invalid, n_pass, resets


class TemporalFilter:
    """Stateful per-ray filter for one lidar with ``beams`` x ``columns`` rays. Feed scans in time order."""

    def __init__(
        self,
        beams: int,
        columns: int,
        config: TemporalFilterConfig = TemporalFilterConfig(),
        vertical_fov_deg: tuple[float, float] | None = None,
    ) -> None:
        if beams <= 0 or columns <= 0:
            raise ValueError(f"TemporalFilter: beams and columns must be positive, got {beams} x {columns}")
        self.beams, self.columns, self.config = int(beams), int(columns), config
        self.vertical_fov_deg = vertical_fov_deg
        self.reset()

    @classmethod
    def for_lidar(
        cls, spec: LidarSpec, config: TemporalFilterConfig = TemporalFilterConfig()
    ) -> TemporalFilter:
        """A filter sized from the rig's lidar (64 x 1024 when the rig does not say)."""
        return cls(spec.beams or 64, spec.columns or 1024, config, spec.vertical_fov_deg)

    def reset(self) -> None:
        # per-ray state stored column-major, (columns, beams): a spinning lidar delivers a column of beams at a
        # time, so the rays of consecutive points are neighbours in memory; the (beams, columns) views below are
        # what the NumPy reference indexes
        shape = (self.columns, self.beams)
        cb = self._cb = {
            "est": np.zeros(shape, np.float64),
            "count": np.zeros(shape, np.int32),
            "last_seen": np.full(shape, -(10**6), np.int64),
            "trend": np.zeros(shape, np.int32),
            "dir": np.zeros(shape + (3,), np.float32),
            "time": np.zeros(shape, np.int64),
            "capture": np.zeros(shape, np.int64),
            "intensity": np.zeros(shape, np.float32),
        }
        self._est, self._count, self._last_seen = cb["est"].T, cb["count"].T, cb["last_seen"].T
        self._trend, self._time, self._capture = cb["trend"].T, cb["time"].T, cb["capture"].T
        self._intensity, self._dir = cb["intensity"].T, cb["dir"].transpose(1, 0, 2)
        self._scan_idx = 0
        self._last_seq: int | None = None

    def _next_index(self, scan: Scan) -> int:
        if scan.seq != self._last_seq:  # packets of one scan share its seq and its scan index
            self._scan_idx += 1
            self._last_seq = scan.seq
        return self._scan_idx

    def update(self, scan: Scan) -> FilteredScan:
        """Filter one scan, or one packet of columns of a scan (packets of one scan share its ``seq``).

        Never raises on bad points: they are counted. One numba pass (:func:`_filter_scan`); the same result as
        :meth:`update_reference`.
        """
        cfg = self.config
        k = self._next_index(scan)
        beam, col = ray_indices(scan, self.beams, self.columns, self.vertical_fov_deg)
        # a packet of columns (fewer points than half the rays) only fills drop-outs inside its own columns
        packet_limit = self.beams * self.columns // 2 if scan.column is not None else 0
        pts, t, inten, b, c, n_fill, n_invalid, n_unindexed, resets = _filter_scan(
            np.ascontiguousarray(scan.points, dtype=np.float32),
            np.ascontiguousarray(beam, dtype=np.int32),
            np.ascontiguousarray(col, dtype=np.int32),
            np.ascontiguousarray(scan.time_ns, dtype=np.int64),
            np.ascontiguousarray(scan.intensity, dtype=np.float32),
            np.int64(scan.capture_ns),
            *(
                self._cb[k]
                for k in ("est", "count", "last_seen", "trend", "dir", "time", "capture", "intensity")
            ),
            k,
            cfg.jump_m,
            cfg.gate_m,
            cfg.trend_scans,
            cfg.max_count,
            cfg.hold_scans,
            cfg.min_count_to_fill,
            packet_limit,
        )
        filled = np.zeros(pts.shape[0], bool)
        filled[pts.shape[0] - n_fill :] = True
        out = Scan(pts, scan.lidar, scan.capture_ns, scan.seq, intensity=inten, time_ns=t, beam=b, column=c)
        return FilteredScan(out, filled, int(n_invalid), int(n_unindexed), int(resets), int(n_fill))

    def update_reference(self, scan: Scan) -> FilteredScan:
        """:meth:`update` written in NumPy around the per-ray kernel: the oracle the fused kernel is tested
        against (and the first implementation, several times slower)."""
        cfg = self.config
        k = self._next_index(scan)
        pts = scan.points.astype(np.float64)
        rng = np.linalg.norm(pts, axis=1) if len(scan) else np.zeros(0)
        good = np.isfinite(rng) & (rng > 1e-6)
        n_invalid = int((~good).sum())
        beam, col = ray_indices(scan, self.beams, self.columns, self.vertical_fov_deg)
        indexed = good & (beam >= 0) & (beam < self.beams) & (col >= 0) & (col < self.columns)
        n_unindexed = int((good & ~indexed).sum())
        ii = np.flatnonzero(indexed)
        out_rng = np.zeros(ii.size, np.float64)
        seen_now = np.zeros((self.beams, self.columns), np.bool_)
        b, c = beam[ii].astype(np.int64), col[ii].astype(np.int64)
        resets = _update(
            b,
            c,
            rng[ii],
            self._est,
            self._count,
            self._last_seen,
            self._trend,
            k,
            cfg.jump_m,
            cfg.gate_m,
            cfg.trend_scans,
            cfg.max_count,
            cfg.hold_scans,
            out_rng,
            seen_now,
        )
        unit = pts[ii] / rng[ii, None]
        self._dir[b, c] = unit
        self._time[b, c] = scan.time_ns[ii]
        self._capture[b, c] = scan.capture_ns
        self._intensity[b, c] = scan.intensity[ii]
        # drop-outs: rays seen recently (and of this packet's columns) but not now
        age = k - self._last_seen
        cand = (~seen_now) & (age >= 1) & (age <= cfg.hold_scans) & (self._count >= cfg.min_count_to_fill)
        if scan.column is not None and len(scan) and len(scan) < self.beams * self.columns // 2:
            # a packet of columns: only fill inside the columns it covers
            cols = np.zeros(self.columns, bool)
            cc = col[(col >= 0) & (col < self.columns)]
            cols[cc] = True
            cand &= cols[None, :]
        fb, fc = np.nonzero(cand)
        filled_pts = (self._dir[fb, fc] * self._est[fb, fc, None]).astype(np.float32)
        filled_time = self._time[fb, fc] + (scan.capture_ns - self._capture[fb, fc])
        passthrough = np.flatnonzero(good & ~indexed)
        points = np.concatenate(
            [(unit * out_rng[:, None]).astype(np.float32), scan.points[passthrough], filled_pts]
        ).reshape(-1, 3)
        time_ns = np.concatenate([scan.time_ns[ii], scan.time_ns[passthrough], filled_time]).astype(np.int64)
        intensity = np.concatenate(
            [scan.intensity[ii], scan.intensity[passthrough], self._intensity[fb, fc]]
        ).astype(np.float32)
        beams_out = np.concatenate([beam[ii], beam[passthrough], fb]).astype(np.int16)
        cols_out = np.concatenate([col[ii], col[passthrough], fc]).astype(np.int16)
        filled = np.zeros(points.shape[0], bool)
        filled[points.shape[0] - fb.size :] = True
        out = Scan(
            points,
            scan.lidar,
            scan.capture_ns,
            scan.seq,
            intensity=intensity,
            time_ns=time_ns,
            beam=beams_out,
            column=cols_out,
        )
        return FilteredScan(out, filled, n_invalid, n_unindexed, int(resets), int(fb.size))
