"""Depth completion along the lidar's rings, then across them (the ``"rings"`` method of :func:`complete`).

A spinning lidar's points land in a camera image as rings: curves that run nearly along the image rows, with
samples a few pixels apart along a ring and several pixels between rings. Neighbours along a ring are the lidar's
true neighbours (the same laser, the next azimuth steps); neighbours across rings may lie on another surface. So:

1. **along the rings**: each empty pixel takes the nearest sample to its left and to its right within one row
   of its own (the same ring) and interpolates linearly between them, when they are at most ``along_gap_px``
   apart; a pixel with a sample on one side only, within ``along_reach_px``, takes that sample. Across a depth
   edge between two samples the interpolation blends the two sides by distance: where the edge lies between
   them is unknown, and that blend is the estimate with the least expected squared error;
2. **across the rings**: each column's empty runs between two filled pixels (at most ``across_gap_px`` rows)
   are interpolated linearly where the two ends agree in depth; where they do not (a depth edge) each pixel
   takes the end whose colour is nearer its own, or, without an image, the nearer end;
3. **the rest** (above the top ring, below the lowest one, wide gaps): each column's first value extends up to
   the top of the frame; below its last value the column's inverse depth goes on along its trend (a plane's
   inverse depth is linear in the pixel coordinates, so the floor and the walls below the lidar's view stay
   planes); then each row's nearest value fills what is left sideways.

Every pass is a sweep in numba, O(pixels); the samples are kept exactly. :func:`complete_rings` also returns
the confidence of each pixel: which of the passes gave it its value.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from numba import njit

from .bands import run_in_bands

__all__ = ["RingsConfig", "complete_rings", "MEASURED", "ALONG_RING", "ACROSS_RINGS", "EXTENDED"]

#: confidence of each pixel of :func:`complete_rings`, higher is surer: a lidar sample; interpolated along a ring
#: (between the lidar's true neighbours); interpolated across rings; extended past the samples (a guess)
MEASURED, ALONG_RING, ACROSS_RINGS, EXTENDED = np.uint8(3), np.uint8(2), np.uint8(1), np.uint8(0)


@dataclass(frozen=True)
class RingsConfig:
    """Parameters of the ``"rings"`` completion (chosen on one KITTI object frame and one KITTI raw scan).

    ``along_gap_px``: the widest gap between two samples of a ring bridged by interpolation;
    ``along_reach_px``: how far a pixel with a sample on one side only (the end of a ring's run) takes it;
    ``across_gap_px``: the tallest run between filled pixels of a column bridged across rings;
    ``edge_ratio``: across rings, two depths further apart than this share of the nearer are two surfaces;
    ``extend_span_px``, ``extend_edge_ratio``: below the lowest sample of a column its inverse depth follows the
    line through the values this many rows apart, when they differ by no more than this share;
    ``row_cost``: how many columns one row of offset counts as when looking for a ring's nearest sample;
    """

    along_gap_px: int = 14
    along_reach_px: int = 4
    across_gap_px: int = 24
    edge_ratio: float = 0.10
    row_cost: float = 2.0
    extend_span_px: int = 16
    extend_edge_ratio: float = 0.5


_DEFAULT = RingsConfig()
_SPLIT_MIN_PIXELS = 60_000


@njit(cache=True, nogil=True)
def _sanitise(sparse, s, out, level, r_lo, r_hi):
    """Rows r_lo..r_hi: samples (finite, positive) into ``s`` and ``out``, 0 elsewhere; ``level`` MEASURED where
    there is a sample, EXTENDED elsewhere. Returns the number of samples."""
    w = sparse.shape[1]
    n = 0
    for r in range(r_lo, r_hi):
        for c in range(w):
            x = sparse[r, c]
            if np.isfinite(x) and x > 0:
                s[r, c] = x
                out[r, c] = x
                level[r, c] = 3
                n += 1
            else:
                s[r, c] = 0
                out[r, c] = 0
                level[r, c] = 0
    return n


@njit(cache=True, nogil=True)
def _neighbours(s, left, right, r_lo, r_hi):
    """Per row: the column of the nearest sample at or left of each pixel (-1 if none), and at or right of it
    (-1 if none). Rows r_lo..r_hi."""
    w = s.shape[1]
    for r in range(r_lo, r_hi):
        last = -1
        for c in range(w):
            if s[r, c] > 0:
                last = c
            left[r, c] = last
        nxt = -1
        for c in range(w - 1, -1, -1):
            if s[r, c] > 0:
                nxt = c
            right[r, c] = nxt


@njit(cache=True, nogil=True, fastmath=True)
def _along(s, left, right, gap, reach, row_cost, out, level, r_lo, r_hi):
    """Pass 1, rows r_lo..r_hi: fill along rings into ``out`` (which holds the samples), marking ``level``."""
    h, w = s.shape
    for r in range(r_lo, r_hi):
        q_lo = max(r - 1, 0)
        q_hi = min(r + 1, h - 1)
        for c in range(w):
            if s[r, c] > 0:
                continue
            a = -1
            ar = -1
            best = 1e9
            b = -1
            br = -1
            bestb = 1e9
            for q in range(q_lo, q_hi + 1):
                dq = row_cost * abs(q - r)
                x = left[q, c]
                if x >= 0 and c - x <= gap:
                    cost = (c - x) + dq
                    if cost < best:
                        best = cost
                        a = x
                        ar = q
                x = right[q, c]
                if x >= 0 and x - c <= gap:
                    cost = (x - c) + dq
                    if cost < bestb:
                        bestb = cost
                        b = x
                        br = q
            if a >= 0 and b >= 0 and b > a:
                t = np.float32((c - a) / (b - a))
                out[r, c] = (np.float32(1.0) - t) * s[ar, a] + t * s[br, b]
                level[r, c] = 2
            elif a >= 0 and c - a <= reach and (b < 0 or b - c > c - a):
                out[r, c] = s[ar, a]
                level[r, c] = 2
            elif b >= 0 and b - c <= reach:
                out[r, c] = s[br, b]
                level[r, c] = 2


@njit(cache=True, nogil=True, fastmath=True)
def _colour_d2(img, r0, c0, r1, c1):
    d = 0.0
    for k in range(3):
        e = float(img[r0, c0, k]) - float(img[r1, c1, k])
        d += e * e
    return d


@njit(cache=True, nogil=True)
def _across(img, has_img, gap, edge, out, level, c_lo, c_hi):
    """Pass 2, columns c_lo..c_hi: each column's empty runs between filled pixels, up to ``gap`` rows. Reads
    row by row (each column's last filled row kept), writes only the runs it fills."""
    h = out.shape[0]
    prev = np.full(c_hi - c_lo, -1, np.int64)
    for r in range(h):
        for c in range(c_lo, c_hi):
            if out[r, c] <= 0 or level[r, c] == 1:
                continue
            p = prev[c - c_lo]
            prev[c - c_lo] = r
            if p < 0 or r - p <= 1 or r - p > gap:
                continue
            da = out[p, c]
            db = out[r, c]
            agree = abs(da - db) <= edge * min(da, db)
            for q in range(p + 1, r):
                if agree:
                    t = np.float32((q - p) / (r - p))
                    out[q, c] = (np.float32(1.0) - t) * da + t * db
                elif has_img:
                    if _colour_d2(img, q, c, p, c) <= _colour_d2(img, q, c, r, c):
                        out[q, c] = da
                    else:
                        out[q, c] = db
                else:
                    out[q, c] = da if q - p <= r - q else db
                level[q, c] = 1


@njit(cache=True, nogil=True)
def _extend_columns(out, span, edge, c_lo, c_hi):
    """Pass 3a, columns c_lo..c_hi: each column's first value up to the top; below its last value the inverse
    depth goes on along the line through the last value and the one ``span`` rows above it (any plane's inverse
    depth is linear in the pixel coordinates, so a floor or a wall below the lidar's view stays that plane), when
    the two are on one surface (within ``edge`` of each other) and the line stays at a positive inverse depth no
    more than 4 times the last's; otherwise the last value is copied down."""
    h = out.shape[0]
    firsts = np.full(c_hi - c_lo, -1, np.int64)
    lasts = np.full(c_hi - c_lo, -1, np.int64)
    for r in range(h):
        for c in range(c_lo, c_hi):
            if out[r, c] > 0:
                if firsts[c - c_lo] < 0:
                    firsts[c - c_lo] = r
                lasts[c - c_lo] = r
    for c in range(c_lo, c_hi):
        first = firsts[c - c_lo]
        last = lasts[c - c_lo]
        if first < 0:
            continue
        for r in range(first):
            out[r, c] = out[first, c]
        up = last - span
        slope = 0.0
        if up >= first and out[up, c] > 0:
            d0 = out[last, c]
            d1 = out[up, c]
            if abs(d0 - d1) <= edge * min(d0, d1):
                slope = (1.0 / d0 - 1.0 / d1) / span
        inv_last = 1.0 / out[last, c]
        for r in range(last + 1, h):
            inv = inv_last + slope * (r - last)
            inv = min(max(inv, 0.25 * inv_last), 4.0 * inv_last)
            out[r, c] = np.float32(1.0 / inv)


@njit(cache=True, nogil=True)
def _extend_rows(out, r_lo, r_hi):
    """Pass 3b, rows r_lo..r_hi: empty pixels take the nearest value in their row."""
    w = out.shape[1]
    for r in range(r_lo, r_hi):
        prev = -1
        for c in range(w):
            if out[r, c] > 0:
                if prev < c - 1:
                    for q in range(prev + 1, c):
                        if prev >= 0 and q - prev <= c - q:
                            out[r, q] = out[r, prev]
                        else:
                            out[r, q] = out[r, c]
                prev = c
        if 0 <= prev < w - 1:
            for q in range(prev + 1, w):
                out[r, q] = out[r, prev]


def complete_rings(
    sparse: np.ndarray, image: np.ndarray | None = None, config: RingsConfig = _DEFAULT, threads: int = 2
) -> tuple[np.ndarray, np.ndarray]:
    """``(dense, confidence)`` from a sparse (H, W) depth image in metres (0, negative or non-finite =
    unknown): dense (H, W) float32 metres and (H, W) uint8 confidence (:data:`MEASURED`, :data:`ALONG_RING`,
    :data:`ACROSS_RINGS`, :data:`EXTENDED`). ``image`` (H, W, 3) uint8 (optional) picks the side of depth edges
    across rings. ``threads``: bands of the image run in this many threads (the result does not depend on it).
    With no sample at all the depth is all zeros (unknown)."""
    raw = np.ascontiguousarray(sparse, dtype=np.float32)
    h, w = raw.shape
    has_img = image is not None
    img = np.ascontiguousarray(image) if has_img else np.zeros((1, 1, 3), np.uint8)
    nt = max(1, int(threads))
    s = np.empty((h, w), np.float32)
    out = np.empty((h, w), np.float32)
    level = np.empty((h, w), np.uint8)
    if sum(run_in_bands(_sanitise, h, nt, h * w, _SPLIT_MIN_PIXELS, raw, s, out, level)) == 0:
        return out, level
    cfg = config
    left = np.empty((h, w), np.int16 if w < 32767 else np.int32)
    right = np.empty((h, w), left.dtype)
    run_in_bands(_neighbours, h, nt, h * w, _SPLIT_MIN_PIXELS, s, left, right)
    run_in_bands(
        _along,
        h,
        nt,
        h * w,
        _SPLIT_MIN_PIXELS,
        s,
        left,
        right,
        int(cfg.along_gap_px),
        int(cfg.along_reach_px),
        float(cfg.row_cost),
        out,
        level,
    )
    run_in_bands(
        _across,
        w,
        nt,
        h * w,
        _SPLIT_MIN_PIXELS,
        img,
        has_img,
        int(cfg.across_gap_px),
        float(cfg.edge_ratio),
        out,
        level,
    )
    run_in_bands(
        _extend_columns,
        w,
        nt,
        h * w,
        _SPLIT_MIN_PIXELS,
        out,
        int(cfg.extend_span_px),
        float(cfg.extend_edge_ratio),
    )
    run_in_bands(_extend_rows, h, nt, h * w, _SPLIT_MIN_PIXELS, out)
    return out, level
