"""The GPU path of depth completion: :func:`complete` with ``depth.complete``'s signature, in CuPy or NumPy.

The same code runs on the GPU (``xp`` = CuPy, ``cupyx.scipy.ndimage``) and on the CPU (``xp`` = NumPy,
``scipy.ndimage``): whole-array operations only, no per-pixel Python and no custom kernel. With ``xp=None`` it
picks CuPy when :func:`available` (CuPy importable and a CUDA device present), NumPy otherwise, so the tests run
the very code a GPU would run and compare it with the numba/OpenCV implementation in
:mod:`teleview.depth.completion`.

- ``"guided"``: the colour-weighted push-pull in inverse depth of ``completion._guided``, written level by level
  as array operations with the same float32/float64 arithmetic and the same colour-weight table; it agrees with the
  numba kernels to float32 rounding (numba's fastmath may fuse or reorder a few float32 operations).
- With CuPy and :data:`FUSED_KERNELS`, each level's push and pull is one fused kernel of the same arithmetic
  (:mod:`teleview.depth._cuda`; compiled and host-checked in the tests, not yet run on a GPU).
- ``"ipbasic"``: the same morphology as ``completion._ipbasic`` with ``ndimage`` filters in place of OpenCV's
  (grey dilation/erosion ignore the border like OpenCV's, median with replicated border, the 5x5 Gaussian with
  OpenCV's fixed sigma-0 taps 1-4-6-4-1 and reflect-101 border); equal to OpenCV up to float32 rounding.

Helpers shared with :mod:`teleview.views.gpu`: :func:`available`, :func:`array_module`, :func:`ndimage_of`,
:func:`asnumpy`.
"""

from __future__ import annotations

import types

import numpy as np

from .completion import (
    _DIAMOND5,
    METHODS,
    CompletionConfig,
)

__all__ = ["available", "array_module", "ndimage_of", "asnumpy", "complete"]

_DEFAULT = CompletionConfig()
_F32 = np.float32

#: Opt-in: with CuPy, run each pyramid level's push and bilinear pull as one fused CUDA kernel
#: (:mod:`teleview.depth._cuda`, the same arithmetic) instead of dozens of array operations. Off by default: the
#: kernels are compiled and checked on the host in the tests, but have not run on a GPU yet.
FUSED_KERNELS = False


# -- choosing the array module ---------------------------------------------------------------------------------
def available() -> bool:
    """True when CuPy imports and sees at least one CUDA device; False otherwise. Never raises."""
    try:
        import cupy

        return int(cupy.cuda.runtime.getDeviceCount()) > 0
    except Exception:  # not installed, no driver, no device, a broken install: no GPU path
        return False


def array_module(xp=None) -> types.ModuleType:
    """The array module to compute with: ``xp`` itself (``numpy``, ``cupy``, or their names), or with ``None``
    CuPy when :func:`available` and NumPy otherwise."""
    if xp is None:
        if available():
            import cupy

            return cupy
        return np
    if isinstance(xp, str):
        if xp == "numpy":
            return np
        if xp == "cupy":
            import cupy

            return cupy
    elif isinstance(xp, types.ModuleType) and xp.__name__ in ("numpy", "cupy"):
        return xp
    raise ValueError(f"xp must be None, numpy, cupy, 'numpy' or 'cupy', got {xp!r}")


def ndimage_of(xp: types.ModuleType) -> types.ModuleType:
    """``cupyx.scipy.ndimage`` for CuPy, ``scipy.ndimage`` for NumPy."""
    if xp is np:
        import scipy.ndimage

        return scipy.ndimage
    import cupyx.scipy.ndimage

    return cupyx.scipy.ndimage


def asnumpy(a) -> np.ndarray:
    """A NumPy array of ``a`` (a CuPy array is copied from the device)."""
    return a.get() if hasattr(a, "get") and not isinstance(a, np.ndarray) else np.asarray(a)


def _on(xp, a, dtype=None):
    """``a`` as an ``xp`` array (uploaded if needed), contiguous, of ``dtype`` when given."""
    if xp is np:
        a = asnumpy(a)
        return np.ascontiguousarray(a, dtype=dtype)
    return xp.ascontiguousarray(xp.asarray(a, dtype=dtype))


# -- IP-Basic (Ku et al. 2018), the morphology of completion._ipbasic ------------------------------------------
_GAUSS5 = np.array([1, 4, 6, 4, 1], np.float64) / 16.0  # OpenCV's getGaussianKernel(5, sigma <= 0)


def _ipbasic(xp, nd, s, max_depth_m: float):
    # max/min filters with mode "nearest": an edge-replicated neighbour is one the symmetric, convex footprint
    # already holds, so the result equals OpenCV's border-ignoring dilate/erode
    m = _F32(max_depth_m)
    valid = s > 0.1
    d = xp.where(valid, m - s, _F32(0)).astype(_F32)
    d = nd.grey_dilation(d, footprint=xp.asarray(_DIAMOND5.astype(bool)), mode="nearest")
    d = nd.minimum_filter(nd.maximum_filter(d, size=5, mode="nearest"), size=5, mode="nearest")  # closing
    d = xp.where(d < 0.1, nd.maximum_filter(d, size=7, mode="nearest"), d)
    # extend each column's top-most valid value to the top of the frame
    valid = d > 0.1
    top = xp.argmax(valid, axis=0)
    top_val = d[top, xp.arange(d.shape[1])]
    above = (xp.arange(d.shape[0])[:, None] < top[None, :]) & valid.any(axis=0)[None, :]
    d = xp.where(above, top_val[None, :], d)
    d = xp.where(d < 0.1, nd.maximum_filter(d, size=31, mode="nearest"), d)
    d = xp.where(d > 0.1, nd.median_filter(d, size=5, mode="nearest"), d)
    g = xp.asarray(_GAUSS5)
    blur = nd.correlate1d(nd.correlate1d(d, g, axis=1, mode="mirror"), g, axis=0, mode="mirror")
    d = xp.where(d > 0.1, blur, d).astype(_F32)
    return xp.where(d > 0.1, m - d, _F32(0)).astype(_F32)


# -- guided push-pull, the arithmetic of completion._guided ------------------------------------------------------
def _phases(xp, a):
    """The four 2x2 phases of ``a`` (zero-padded to even size) in the order (0,0), (0,1), (1,0), (1,1)."""
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = xp.pad(a, [(0, h % 2), (0, w % 2)] + [(0, 0)] * (a.ndim - 2))
    return a[0::2, 0::2], a[0::2, 1::2], a[1::2, 0::2], a[1::2, 1::2]


def _push(xp, val, wgt, col, guide, ignore):
    """One pyramid step up (``completion._push_all``): products in float32, sums in float64, in the same order."""
    h, w = val.shape
    inb = _phases(xp, xp.ones((h, w), np.float64))
    n = inb[0] + inb[1] + inb[2] + inb[3]
    vs, ws, cs, gs, igs = (_phases(xp, a) for a in (val, wgt, col, guide, ignore))
    sw = sv = sc = sg = None
    for k in range(4):
        known = ws[k] > 0
        wk = xp.where(known, ws[k], _F32(0))
        pv = xp.where(known, wk * vs[k], _F32(0)).astype(np.float64)
        pc = xp.where(known[..., None], wk[..., None] * cs[k], _F32(0)).astype(np.float64)
        gk = gs[k].astype(np.float64)
        wk = wk.astype(np.float64)
        if k == 0:
            sw, sv, sc, sg = wk, pv, pc, gk
        else:
            sw, sv, sc, sg = sw + wk, sv + pv, sc + pc, sg + gk
    ig = (igs[0] | igs[1] | igs[2] | igs[3]).astype(np.uint8)
    has = sw > 0
    safe = xp.where(has, sw, 1.0)
    v2 = xp.where(has, sv / safe, 0.0).astype(_F32)
    c2 = xp.where(has[..., None], sc / safe[..., None], 0.0).astype(_F32)
    g2 = (sg / n[..., None]).astype(_F32)
    return v2, sw.astype(_F32), c2, g2, ig, bool(has.all())


def _parents(xp, n_fine: int, n_coarse: int):
    """Per fine row (or column): the two bilinear coarse parents, clipped, whether each is inside, and the
    float32 fraction towards the second (pixel centres: coarse = (fine + 0.5) / 2 - 0.5)."""
    y = (xp.arange(n_fine, dtype=np.float64) + 0.5) * 0.5 - 0.5
    i0 = xp.floor(y).astype(np.int64)
    frac = (y - i0).astype(_F32)
    idx = [xp.clip(i0 + k, 0, n_coarse - 1) for k in (0, 1)]
    inside = [(i0 + k >= 0) & (i0 + k < n_coarse) for k in (0, 1)]
    return idx, inside, frac


def _pull_bilinear(xp, val, wgt, guide, ignore, cval, cok, ccol, inv_sigma2):
    """``completion._pull_bilinear``: float32 weights (bilinear + 0.05) times (1 / (1 + d^2 / sigma^2))^2."""
    h, w = val.shape
    hc, wc = cval.shape
    ridx, rin, fy = _parents(xp, h, hc)
    cidx, cin, fx = _parents(xp, w, wc)
    g = guide.astype(_F32)
    ign = ignore != 0
    inv_s2 = _F32(inv_sigma2)
    one = _F32(1.0)
    sw = xp.zeros((h, w), _F32)
    sv = xp.zeros((h, w), _F32)
    for dr in range(2):
        wy = fy if dr == 1 else one - fy
        for dc in range(2):
            wx = fx if dc == 1 else one - fx
            rr, cc = ridx[dr][:, None], cidx[dc][None, :]
            ok = rin[dr][:, None] & cin[dc][None, :] & (cok[rr, cc] != 0)
            ws = wx[None, :] * wy[:, None] + _F32(0.05)
            e = ccol[rr, cc] - g
            wcol = one / (
                one + (e[..., 0] * e[..., 0] + e[..., 1] * e[..., 1] + e[..., 2] * e[..., 2]) * inv_s2
            )
            wc_w = ws * wcol * wcol + _F32(1e-12)
            ww = xp.where(ign, ws, wc_w)
            sw = sw + xp.where(ok, ww, _F32(0))
            sv = sv + xp.where(ok, ww * cval[rr, cc], _F32(0))
    return _finish_pull(xp, val, wgt, sw, sv)


def _pull_radius(xp, val, wgt, guide, ignore, cval, cok, ccol, inv_sigma2, radius):
    """``completion._pull`` for ``radius`` >= 1: (2r+1)^2 coarse cells, weights 1/(1+d^2) times colour, float64."""
    h, w = val.shape
    hc, wc = cval.shape
    yr = (xp.arange(h, dtype=np.float64) + 0.5) * 0.5 - 0.5
    xc = (xp.arange(w, dtype=np.float64) + 0.5) * 0.5 - 0.5
    r0 = xp.floor(yr + 0.5).astype(np.int64)
    c0 = xp.floor(xc + 0.5).astype(np.int64)
    g = guide.astype(_F32)
    ign = ignore != 0
    sw = xp.zeros((h, w), np.float64)
    sv = xp.zeros((h, w), np.float64)
    for dr in range(-radius, radius + 1):
        rr_raw = r0 + dr
        rr = xp.clip(rr_raw, 0, hc - 1)
        dy = rr_raw - yr
        for dc in range(-radius, radius + 1):
            cc_raw = c0 + dc
            cc = xp.clip(cc_raw, 0, wc - 1)
            dx = cc_raw - xc
            ok = (
                ((rr_raw >= 0) & (rr_raw < hc))[:, None]
                & ((cc_raw >= 0) & (cc_raw < wc))[None, :]
                & (cok[rr[:, None], cc[None, :]] != 0)
            )
            ws = 1.0 / (1.0 + dx[None, :] * dx[None, :] + dy[:, None] * dy[:, None])
            e = ccol[rr[:, None], cc[None, :]] - g
            q = (e[..., 0] * e[..., 0] + e[..., 1] * e[..., 1] + e[..., 2] * e[..., 2]).astype(np.float64)
            wcol = xp.where(ign, 1.0, 1.0 / (1.0 + q * inv_sigma2))
            ww = ws * wcol * wcol + 1e-12
            sw = sw + xp.where(ok, ww, 0.0)
            sv = sv + xp.where(ok, ww * cval[rr[:, None], cc[None, :]], 0.0)
    return _finish_pull(xp, val, wgt, sw, sv)


def _finish_pull(xp, val, wgt, sw, sv):
    sampled = wgt > 0
    filled = sw > 0
    pulled = xp.where(filled, sv / xp.where(filled, sw, 1), 0).astype(_F32)
    out = xp.where(sampled, val, pulled).astype(_F32)
    return out, (sampled | filled).astype(np.uint8)


def _pull_colour(xp, wgt, col, ccol):
    """``completion._pull_colour``: an unsampled cell takes its coarse parent's colour."""
    h, w = wgt.shape
    hc, wc = ccol.shape[:2]
    rr = xp.minimum(xp.arange(h) // 2, hc - 1)
    cc = xp.minimum(xp.arange(w) // 2, wc - 1)
    return xp.where((wgt > 0)[..., None], col, ccol[rr[:, None], cc[None, :]])


def _fused(xp) -> bool:
    return FUSED_KERNELS and xp is not np


def _push_fused(xp, val, wgt, col, guide, ignore):
    """:func:`_push` as one kernel (``_cuda.COMPLETION_SOURCE`` ``tv_push_*``)."""
    from . import _cuda

    h, w = val.shape
    h2, w2 = (h + 1) // 2, (w + 1) // 2
    v2, w2a = xp.empty((h2, w2), _F32), xp.empty((h2, w2), _F32)
    c2, g2 = xp.empty((h2, w2, 3), _F32), xp.empty((h2, w2, 3), _F32)
    i2 = xp.empty((h2, w2), np.uint8)
    name = "tv_push_u8" if col.dtype == np.uint8 else "tv_push_f32"
    col, guide = xp.ascontiguousarray(col), xp.ascontiguousarray(guide)
    ints = tuple(np.int32(v) for v in (h, w, h2, w2))
    _cuda.launch(
        _cuda.COMPLETION_SOURCE, name, h2 * w2, (val, wgt, col, guide, ignore, *ints, v2, w2a, c2, g2, i2)
    )
    return v2, w2a, c2, g2, i2, bool((w2a > 0).all())


def _pull_fused(xp, val, wgt, guide, ignore, cval, cok, ccol, inv_sigma2):
    """:func:`_pull_bilinear` as one kernel (``_cuda.COMPLETION_SOURCE`` ``tv_pull_*``)."""
    from . import _cuda

    h, w = val.shape
    hc, wc = cval.shape
    out, ok = xp.empty((h, w), _F32), xp.empty((h, w), np.uint8)
    name = "tv_pull_u8" if guide.dtype == np.uint8 else "tv_pull_f32"
    args = (val, wgt, xp.ascontiguousarray(guide), ignore, cval, cok, xp.ascontiguousarray(ccol))
    ints = tuple(np.int32(v) for v in (h, w, hc, wc))
    _cuda.launch(_cuda.COMPLETION_SOURCE, name, h * w, (*args, *ints, _F32(inv_sigma2), out, ok))
    return out, ok


def _guided(xp, s, image, cfg: CompletionConfig, ignore):
    ok = xp.isfinite(s) & (s > 0)
    x = xp.where(ok, s, _F32(1)).astype(np.float64)
    val = xp.where(ok, 1.0 / x if cfg.inverse_depth else x, 0.0).astype(_F32)
    wgt = ok.astype(_F32)
    ign = xp.zeros(s.shape, np.uint8) if ignore is None else _on(xp, ignore, np.bool_).astype(np.uint8)
    vals, wgts, cols, guides, ignores = [val], [wgt], [image], [image], [ign]
    push = _push_fused if _fused(xp) else _push
    while min(vals[-1].shape) > 1:
        v2, w2, c2, g2, i2, all_known = push(xp, vals[-1], wgts[-1], cols[-1], guides[-1], ignores[-1])
        vals.append(v2)
        wgts.append(w2)
        cols.append(c2)
        guides.append(g2)
        ignores.append(i2)
        if all_known:  # every cell holds a sample: nothing above would be used
            break
    if not bool((wgts[-1] > 0).any()):
        return xp.zeros(s.shape, _F32)
    inv_sigma2 = 1.0 / (cfg.colour_sigma * cfg.colour_sigma)
    top = len(vals) - 1
    cur_val, cur_ok, cur_col = vals[top], (wgts[top] > 0).astype(np.uint8), cols[top]
    for lvl in range(top - 1, -1, -1):
        args = (xp, vals[lvl], wgts[lvl], guides[lvl], ignores[lvl], cur_val, cur_ok, cur_col, inv_sigma2)
        if cfg.radius == 0:
            new_val, new_ok = (_pull_fused if _fused(xp) else _pull_bilinear)(*args)
        else:
            new_val, new_ok = _pull_radius(*args, int(cfg.radius))
        if lvl > 0:
            cur_col = _pull_colour(xp, wgts[lvl], cols[lvl], cur_col)
        cur_val, cur_ok = new_val, new_ok
    if cfg.inverse_depth:
        pos = cur_val > 0
        cur_val = xp.where(pos, _F32(1) / xp.where(pos, cur_val, _F32(1)), cur_val).astype(_F32)
    return cur_val


def complete(
    sparse,
    image=None,
    method: str = "guided",
    config: CompletionConfig = _DEFAULT,
    ignore_colour=None,
    xp=None,
    to_host: bool = True,
):
    """``depth.complete`` on the GPU path: dense (H, W) float32 depth in metres from ``sparse`` (H, W) float32
    metres, 0 = unknown, with the same methods, validation and errors.

    ``image`` (H, W, 3) uint8 RGB (``"guided"`` only), ``ignore_colour`` (H, W) bool. Inputs may be NumPy or
    (with CuPy) device arrays. ``xp``: see :func:`array_module` (``None``: CuPy when a CUDA device is present).
    ``to_host``: return a NumPy array (default); ``False`` keeps a CuPy result on the device.
    """
    mod = array_module(xp)
    s = _on(mod, sparse, _F32)
    if s.ndim != 2:
        raise ValueError(f"complete: sparse depth must be (H, W), got shape {s.shape}")
    if method == "ipbasic":
        s = mod.where(mod.isfinite(s) & (s > 0), s, _F32(0)).astype(_F32)
        out = _ipbasic(mod, ndimage_of(mod), s, config.ipbasic_max_depth_m)
    elif method == "guided":
        if image is None:
            raise ValueError("complete: method 'guided' needs the RGB image of the same camera")
        if not hasattr(image, "shape"):
            image = np.asarray(image)
        if tuple(image.shape) != s.shape + (3,) or image.dtype != np.uint8:
            raise ValueError(
                f"complete: image must be (H, W, 3) uint8 matching sparse {s.shape}, "
                f"got {tuple(image.shape)} {image.dtype}"
            )
        if ignore_colour is not None and tuple(np.shape(ignore_colour)) != s.shape:
            raise ValueError(
                f"complete: ignore_colour must be {s.shape}, got {tuple(np.shape(ignore_colour))}"
            )
        out = _guided(mod, s, _on(mod, image, np.uint8), config, ignore_colour)
    elif method == "rings":  # sweeps along rows and columns: on the CPU (numba), the result moved back
        from .completion import complete as cpu_complete

        host = cpu_complete(
            asnumpy(s),
            None if image is None else asnumpy(_on(mod, image, np.uint8)),
            method="rings",
            config=config,
        )
        out = mod.asarray(host)
    else:
        raise ValueError(f"complete: method must be one of {METHODS}, got {method!r}")
    return asnumpy(out) if to_host else out
