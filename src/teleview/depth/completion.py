"""Depth completion: sparse depth (H, W) float32 metres, 0 = unknown, to a dense depth image.

Three methods behind one function, :func:`complete`:

- ``"ipbasic"``: the morphological baseline written from the description in Ku, Harakeh and Waslander,
  "In Defense of Classical Image Processing: Fast Depth Completion on the CPU" (CRV 2018), the "fast" variant:
  invert, 5x5 diamond dilation, 5x5 closing, 7x7 small-hole fill, extension to the top of the frame, 31x31
  large-hole fill, 5x5 median and 5x5 Gaussian blur, invert back. It ignores the image.
- ``"guided"`` (default): teleview's RGB-guided, edge-aware push-pull. The sparse samples are averaged up an image
  pyramid (push); going back down (pull), each pixel without a sample takes a weighted mean of the coarser cells
  around it, each weighted by its distance and by how close the colour of the samples it holds is to the pixel's
  colour, so depth does not bleed across colour edges. Samples are kept exactly. It runs in numba, O(pixels).
- ``"rings"``: completion along the lidar's rings (the sample's true neighbours), then across them, then
  extension along each column's plane (:mod:`teleview.depth.rings`). The image is optional (it picks the side
  of depth edges across rings). On real lidar scans it beats IP-Basic (64 beams) and linear interpolation
  (32 beams) at the held-out points; ``teleview eval depth`` measures it. It runs in numba, O(pixels).

Both fill every pixel (the whole frame, extrapolated where nothing is known) and never return NaN.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from .bands import run_in_bands
from .rings import RingsConfig, complete_rings

__all__ = ["CompletionConfig", "complete", "METHODS"]

METHODS = ("guided", "ipbasic", "rings")


@dataclass(frozen=True)
class CompletionConfig:
    """Parameters of the guided method.

    ``colour_sigma`` is the RGB distance (0..255 units, Euclidean) at which a coarse cell's weight halves;
    ``radius`` the coarse cells looked at on each pull step: 0 = the 2x2 bilinear parents, r = (2r+1)^2 around.
    ``inverse_depth``: interpolate 1/depth, in which any plane is linear in the pixel coordinates (and near
    surfaces win at edges). ``ipbasic_max_depth_m`` is IP-Basic's inversion constant (100 m in the paper).
    ``rings``: the parameters of the ``"rings"`` method (:class:`teleview.depth.rings.RingsConfig`).
    ``threads``: the large pyramid levels are split into this many bands of rows, one thread each (OpenCV runs
    IP-Basic's filters on all cores too); the result does not depend on it.
    """

    colour_sigma: float = 6.0
    inverse_depth: bool = True
    radius: int = 0
    ipbasic_max_depth_m: float = 100.0
    threads: int = 2
    rings: RingsConfig = RingsConfig()


_DEFAULT = CompletionConfig()

# -- IP-Basic (Ku et al. 2018) --------------------------------------------------------------------------------
_DIAMOND5 = np.array(
    [[0, 0, 1, 0, 0], [0, 1, 1, 1, 0], [1, 1, 1, 1, 1], [0, 1, 1, 1, 0], [0, 0, 1, 0, 0]], dtype=np.uint8
)
_FULL5 = np.ones((5, 5), np.uint8)
_FULL7 = np.ones((7, 7), np.uint8)
_FULL31 = np.ones((31, 31), np.uint8)


@njit(cache=True, nogil=True)
def _extend_to_top(d: np.ndarray) -> None:
    """Each column: copy its top-most valid value into the empty pixels above it (in place)."""
    h, w = d.shape
    for c in range(w):
        top = -1
        for r in range(h):
            if d[r, c] > 0.1:
                top = r
                break
        if top > 0:
            v = d[top, c]
            for r in range(top):
                d[r, c] = v


def _ipbasic(sparse: np.ndarray, max_depth_m: float) -> np.ndarray:
    d = sparse.astype(np.float32, copy=True)
    valid = d > 0.1
    d[valid] = max_depth_m - d[valid]
    d[~valid] = 0
    d = cv2.dilate(d, _DIAMOND5)
    d = cv2.morphologyEx(d, cv2.MORPH_CLOSE, _FULL5)
    empty = d < 0.1
    d[empty] = cv2.dilate(d, _FULL7)[empty]
    _extend_to_top(d)
    empty = d < 0.1
    d[empty] = cv2.dilate(d, _FULL31)[empty]
    valid = d > 0.1
    med = cv2.medianBlur(d, 5)
    d[valid] = med[valid]
    valid = d > 0.1
    blur = cv2.GaussianBlur(d, (5, 5), 0)
    d[valid] = blur[valid]
    out = np.zeros_like(d)
    valid = d > 0.1
    out[valid] = max_depth_m - d[valid]
    return out


# -- guided push-pull -----------------------------------------------------------------------------------------
@njit(cache=True, nogil=True)
def _sanitise(sparse, inverse, val, wgt, r_lo, r_hi):
    """Rows r_lo..r_hi of the sparse depth (or its inverse) with non-finite and non-positive values set to 0,
    and its 0/1 weights, written into the zeroed ``val`` and ``wgt``."""
    w = sparse.shape[1]
    for r in range(r_lo, r_hi):
        for c in range(w):
            x = sparse[r, c]
            if np.isfinite(x) and x > 0:
                val[r, c] = 1.0 / x if inverse else x
                wgt[r, c] = 1.0


@njit(cache=True, nogil=True)
def _push_all(val, wgt, col, guide, ignore, v2, w2a, c2, g2, i2, r_lo, r_hi):
    """One pyramid step up in one pass, coarse rows r_lo..r_hi, into the zeroed coarse arrays: sample-weighted
    value (v2) and sample colour (c2), sample count (w2a), mean guide colour (g2), any-ignored (i2); returns
    whether every coarse cell of those rows holds a sample (the pyramid can stop there)."""
    h, w = val.shape
    w2 = v2.shape[1]
    all_known = True
    for r in range(r_lo, r_hi):
        for c in range(w2):
            sw = 0.0
            sv = 0.0
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            m0 = 0.0
            m1 = 0.0
            m2 = 0.0
            n = 0
            ig = 0
            for dr in range(2):
                rr = 2 * r + dr
                if rr >= h:
                    continue
                for dc in range(2):
                    cc = 2 * c + dc
                    if cc >= w:
                        continue
                    n += 1
                    m0 += guide[rr, cc, 0]
                    m1 += guide[rr, cc, 1]
                    m2 += guide[rr, cc, 2]
                    if ignore[rr, cc]:
                        ig = 1
                    ww = wgt[rr, cc]
                    if ww > 0:
                        sw += ww
                        sv += ww * val[rr, cc]
                        s0 += ww * col[rr, cc, 0]
                        s1 += ww * col[rr, cc, 1]
                        s2 += ww * col[rr, cc, 2]
            g2[r, c, 0] = m0 / n
            g2[r, c, 1] = m1 / n
            g2[r, c, 2] = m2 / n
            i2[r, c] = ig
            if sw > 0:
                w2a[r, c] = sw
                v2[r, c] = sv / sw
                c2[r, c, 0] = s0 / sw
                c2[r, c, 1] = s1 / sw
                c2[r, c, 2] = s2 / sw
            else:
                all_known = False
    return all_known


@njit(cache=True, nogil=True, fastmath=True)
def _pull(
    val, wgt, guide, ignore, coarse_val, coarse_ok, coarse_col, inv_sigma2, radius, out, ok, r_lo, r_hi
):
    """Fill pixels without samples from the coarser level, weighting coarse cells by distance and colour.
    Rows r_lo..r_hi, written into ``out`` (every pixel) and the zeroed ``ok``."""
    h, w = val.shape
    hc, wc = coarse_val.shape
    for r in range(r_lo, r_hi):
        for c in range(w):
            if wgt[r, c] > 0:
                out[r, c] = val[r, c]
                ok[r, c] = 1
                continue
            # position of this pixel centre in coarse pixel coordinates
            yr = (r + 0.5) * 0.5 - 0.5
            xc = (c + 0.5) * 0.5 - 0.5
            if radius == 0:
                r0 = int(np.floor(yr))
                c0 = int(np.floor(xc))
                lo = 0
                hi = 2
            else:
                r0 = int(np.floor(yr + 0.5))
                c0 = int(np.floor(xc + 0.5))
                lo = -radius
                hi = radius + 1
            sw = 0.0
            sv = 0.0
            g0 = guide[r, c, 0]
            g1 = guide[r, c, 1]
            g2 = guide[r, c, 2]
            ign = ignore[r, c] != 0
            for dr in range(lo, hi):
                rr = r0 + dr
                if rr < 0 or rr >= hc:
                    continue
                for dc in range(lo, hi):
                    cc = c0 + dc
                    if cc < 0 or cc >= wc or coarse_ok[rr, cc] == 0:
                        continue
                    dy = rr - yr
                    dx = cc - xc
                    if radius == 0:
                        ws = (1.0 - abs(dx)) * (1.0 - abs(dy)) + 0.05
                    else:
                        ws = 1.0 / (1.0 + dx * dx + dy * dy)
                    if ign:
                        wcol = 1.0
                    else:
                        e0 = coarse_col[rr, cc, 0] - g0
                        e1 = coarse_col[rr, cc, 1] - g1
                        e2 = coarse_col[rr, cc, 2] - g2
                        wcol = 1.0 / (1.0 + (e0 * e0 + e1 * e1 + e2 * e2) * inv_sigma2)
                    ww = ws * wcol * wcol + 1e-12
                    sw += ww
                    sv += ww * coarse_val[rr, cc]
            if sw > 0:
                out[r, c] = sv / sw
                ok[r, c] = 1
            else:
                out[r, c] = 0.0


@njit(cache=True, nogil=True, fastmath=True, inline="always")
def _colour_weight(coarse_col, rr, cc, g0, g1, g2, inv_s2, ws):
    """Bilinear weight ``ws`` times the colour weight (1 / (1 + d^2 / sigma^2))^2 of coarse cell (rr, cc)."""
    e0 = coarse_col[rr, cc, 0] - g0
    e1 = coarse_col[rr, cc, 1] - g1
    e2 = coarse_col[rr, cc, 2] - g2
    wcol = np.float32(1.0) / (np.float32(1.0) + (e0 * e0 + e1 * e1 + e2 * e2) * inv_s2)
    return ws * wcol * wcol + np.float32(1e-12)


@njit(cache=True, nogil=True, fastmath=True)
def _pull_bilinear(
    val, wgt, guide, ignore, coarse_val, coarse_ok, coarse_col, inv_sigma2, out, ok, r_lo, r_hi
):
    """The 2x2 (bilinear parents) pull of :func:`_pull`, specialised in float32, with a branch-free path for a
    pixel whose four parents all exist and hold values. Rows r_lo..r_hi, written into ``out`` (every pixel) and
    the zeroed ``ok``."""
    h, w = val.shape
    hc, wc = coarse_val.shape
    inv_s2 = np.float32(inv_sigma2)
    one = np.float32(1.0)
    base = np.float32(0.05)
    for r in range(r_lo, r_hi):
        yr = (r + 0.5) * 0.5 - 0.5
        r0 = int(np.floor(yr))
        fy = np.float32(yr - r0)
        row_inside = r0 >= 0 and r0 + 1 < hc
        for c in range(w):
            if wgt[r, c] > 0:
                out[r, c] = val[r, c]
                ok[r, c] = 1
                continue
            xc = (c + 0.5) * 0.5 - 0.5
            c0 = int(np.floor(xc))
            fx = np.float32(xc - c0)
            g0 = np.float32(guide[r, c, 0])
            g1 = np.float32(guide[r, c, 1])
            g2 = np.float32(guide[r, c, 2])
            if (
                row_inside
                and c0 >= 0
                and c0 + 1 < wc
                and ignore[r, c] == 0
                and coarse_ok[r0, c0] != 0
                and coarse_ok[r0, c0 + 1] != 0
                and coarse_ok[r0 + 1, c0] != 0
                and coarse_ok[r0 + 1, c0 + 1] != 0
            ):
                w00 = _colour_weight(coarse_col, r0, c0, g0, g1, g2, inv_s2, (one - fx) * (one - fy) + base)
                w01 = _colour_weight(coarse_col, r0, c0 + 1, g0, g1, g2, inv_s2, fx * (one - fy) + base)
                w10 = _colour_weight(coarse_col, r0 + 1, c0, g0, g1, g2, inv_s2, (one - fx) * fy + base)
                w11 = _colour_weight(coarse_col, r0 + 1, c0 + 1, g0, g1, g2, inv_s2, fx * fy + base)
                sw = w00 + w01 + w10 + w11
                sv = (
                    w00 * coarse_val[r0, c0]
                    + w01 * coarse_val[r0, c0 + 1]
                    + w10 * coarse_val[r0 + 1, c0]
                    + w11 * coarse_val[r0 + 1, c0 + 1]
                )
                out[r, c] = sv / sw
                ok[r, c] = 1
                continue
            ign = ignore[r, c] != 0
            sw = np.float32(0.0)
            sv = np.float32(0.0)
            for dr in range(2):
                rr = r0 + dr
                if rr < 0 or rr >= hc:
                    continue
                wy = fy if dr == 1 else one - fy
                for dc in range(2):
                    cc = c0 + dc
                    if cc < 0 or cc >= wc or coarse_ok[rr, cc] == 0:
                        continue
                    wx = fx if dc == 1 else one - fx
                    ws = wx * wy + base
                    ww = ws if ign else _colour_weight(coarse_col, rr, cc, g0, g1, g2, inv_s2, ws)
                    sw += ww
                    sv += ww * coarse_val[rr, cc]
            if sw > 0:
                out[r, c] = sv / sw
                ok[r, c] = 1
            else:
                out[r, c] = 0.0


@njit(cache=True, nogil=True)
def _pull_colour(wgt, col, coarse_col, coarse_ok):
    """Colour each filled pixel carries to the next finer level: its sample colour, else its coarse parent's."""
    h, w = wgt.shape
    hc, wc = coarse_ok.shape
    out = col.copy()
    for r in range(h):
        for c in range(w):
            if wgt[r, c] > 0:
                continue
            rr = min(r // 2, hc - 1)
            cc = min(c // 2, wc - 1)
            for k in range(3):
                out[r, c, k] = coarse_col[rr, cc, k]
    return out


_SPLIT_MIN_PIXELS = 60_000  # levels smaller than this run in one thread (the hand-off would cost more)


def _by_rows(kernel, h: int, w: int, threads: int, *args) -> list:
    """``kernel(*args, r_lo, r_hi)`` over bands of rows, in ``threads`` threads for a large level."""
    return run_in_bands(kernel, h, threads, h * w, _SPLIT_MIN_PIXELS, *args)


def _guided(
    sparse: np.ndarray, image: np.ndarray, cfg: CompletionConfig, ignore: np.ndarray | None
) -> np.ndarray:
    h, w = sparse.shape
    nt = max(1, int(cfg.threads))
    val = np.zeros((h, w), np.float32)
    wgt = np.zeros((h, w), np.float32)
    _by_rows(_sanitise, h, w, nt, sparse, bool(cfg.inverse_depth), val, wgt)
    guide = image  # level 0 colours stay uint8 (no full-size float copy)
    ign = np.zeros(val.shape, np.uint8) if ignore is None else np.ascontiguousarray(ignore, dtype=np.uint8)
    ignores = [ign]
    vals, wgts, cols, guides = [val], [wgt], [guide], [guide]
    while min(vals[-1].shape) > 1:
        hh, ww = vals[-1].shape
        h2, w2 = (hh + 1) // 2, (ww + 1) // 2
        v2 = np.zeros((h2, w2), np.float32)
        wa = np.zeros((h2, w2), np.float32)
        c2 = np.zeros((h2, w2, 3), np.float32)
        g2 = np.zeros((h2, w2, 3), np.float32)
        i2 = np.zeros((h2, w2), np.uint8)
        known = _by_rows(
            _push_all, h2, w2, nt, vals[-1], wgts[-1], cols[-1], guides[-1], ignores[-1], v2, wa, c2, g2, i2
        )
        vals.append(v2)
        wgts.append(wa)
        cols.append(c2)
        guides.append(g2)
        ignores.append(i2)
        if all(known):  # every cell holds a sample: nothing above would be used
            break
    if not wgts[-1].any():
        return np.zeros_like(val)
    inv_sigma2 = 1.0 / (cfg.colour_sigma * cfg.colour_sigma)
    top = len(vals) - 1
    cur_val = vals[top]
    cur_ok = (wgts[top] > 0).astype(np.uint8)
    cur_col = cols[top]
    kernel, extra = (_pull_bilinear, ()) if cfg.radius == 0 else (_pull, (int(cfg.radius),))
    for lvl in range(top - 1, -1, -1):
        hh, ww = vals[lvl].shape
        new_val = np.empty((hh, ww), np.float32)
        new_ok = np.zeros((hh, ww), np.uint8)
        args = (vals[lvl], wgts[lvl], guides[lvl], ignores[lvl], cur_val, cur_ok, cur_col, inv_sigma2, *extra)
        _by_rows(kernel, hh, ww, nt, *args, new_val, new_ok)
        if lvl > 0:
            # coarse cells without samples inherit their colour from what filled them (their parent's samples)
            cur_col = _pull_colour(wgts[lvl], cols[lvl], cur_col, cur_ok)
        cur_val, cur_ok = new_val, new_ok
    if cfg.inverse_depth:
        np.divide(1.0, cur_val, out=cur_val, where=cur_val > 0)
    return cur_val


def complete(
    sparse: np.ndarray,
    image: np.ndarray | None = None,
    method: str = "guided",
    config: CompletionConfig = _DEFAULT,
    ignore_colour: np.ndarray | None = None,
) -> np.ndarray:
    """Dense (H, W) float32 depth in metres from ``sparse`` (H, W) float32 metres, 0 = unknown.

    ``image`` is the (H, W, 3) uint8 RGB image of the same camera (required by ``"guided"``, optional for
    ``"rings"``, ignored by ``"ipbasic"``). ``ignore_colour`` (H, W) bool marks pixels whose colour does not belong to the depth being
    completed (an occluder in front of it); they are filled by distance alone. Non-finite or negative sparse
    values count as unknown. With no sample at all the result is all zeros (unknown), never an exception.
    """
    s = np.ascontiguousarray(sparse, dtype=np.float32)
    if s.ndim != 2:
        raise ValueError(f"complete: sparse depth must be (H, W), got shape {s.shape}")
    if method == "ipbasic":
        return _ipbasic(
            np.where(np.isfinite(s) & (s > 0), s, 0).astype(np.float32), config.ipbasic_max_depth_m
        )
    if method == "rings":
        img = None
        if image is not None:
            img = np.asarray(image)
            if img.shape != s.shape + (3,) or img.dtype != np.uint8:
                raise ValueError(
                    f"complete: image must be (H, W, 3) uint8 matching sparse {s.shape}, got {img.shape} {img.dtype}"
                )
        return complete_rings(s, img, config.rings, config.threads)[0]
    if method == "guided":
        if image is None:
            raise ValueError("complete: method 'guided' needs the RGB image of the same camera")
        img = np.asarray(image)
        if img.shape != s.shape + (3,) or img.dtype != np.uint8:
            raise ValueError(
                f"complete: image must be (H, W, 3) uint8 matching sparse {s.shape}, got {img.shape} {img.dtype}"
            )
        if ignore_colour is not None and np.shape(ignore_colour) != s.shape:
            raise ValueError(f"complete: ignore_colour must be {s.shape}, got {np.shape(ignore_colour)}")
        return _guided(s, np.ascontiguousarray(img), config, ignore_colour)
    raise ValueError(f"complete: method must be one of {METHODS}, got {method!r}")
