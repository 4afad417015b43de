"""The GPU path of novel views: :func:`render` with ``views.render``'s signature, in CuPy or NumPy.

The same code runs on the GPU (``xp`` = CuPy) and on the CPU (``xp`` = NumPy); ``xp=None`` picks CuPy when
:func:`teleview.depth.gpu.available`. Whole-array operations only (no per-pixel Python, no custom kernel), the
arithmetic of :mod:`teleview.views.novel`'s numba kernels:

- **Splatting.** Every source pixel with depth is lifted, moved into the virtual camera and projected at once.
  The z-buffer is one scatter-min (``cupyx.scatter_min`` / ``np.minimum.at``) of a 64-bit key per splatted
  pixel: the float32 bits of the depth (positive floats order like their bits) above the source pixel's index,
  so the nearest surface wins and, at equal depth, the first source pixel in scan order, as in the numba loop
  (which compares the float64 depth with the stored float32 one: the two can differ only between surfaces less
  than one float32 step apart). Splats of half-size r are the (2r+1)^2 offsets, one array pass per offset.
- **Blending.** Per pixel the cameras within ``blend_rel_depth`` of the nearest surface, weighted by closeness of
  the camera centres, in float64 and camera order like ``novel._merge``.
- **Hole filling.** ``novel.fill_holes``' far-biased push-pull, level by level as arrays; a view mostly of holes
  is filled at half resolution like ``novel.render`` (2x2 area and nearest downsampling equal OpenCV's; the
  upsampling is exact bilinear with round-half-up, where OpenCV's fixed-point ``INTER_LINEAR`` differs by one grey
  level on a few percent of the filled pixels; at odd sizes OpenCV's general area resampling is written as weight
  matrices, equal to its rounding).

With CuPy and ``teleview.depth.gpu.FUSED_KERNELS`` the splat is one kernel, :data:`SPLAT_SOURCE` (compiled and
checked on the host in the tests, not yet run on a GPU).

Source images of another size than their depth are resampled on the host with OpenCV (``geometry.resize_to``), as
the CPU path does; the pipeline passes them at depth resolution already.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from teleview.depth import gpu as _dgpu
from teleview.depth.gpu import array_module, asnumpy
from teleview.geometry import CameraModel, normalised_grid, resize_to
from teleview.rig import Rig

from .novel import RenderConfig, RenderResult

__all__ = ["render", "fill_holes", "resolve_backend"]

_F32 = np.float32
_EMPTY = np.uint64(0xFFFFFFFFFFFFFFFF)
_GRIDS: dict[tuple, tuple[CameraModel, object]] = {}


def _device_grid(xp, camera: CameraModel, h: int, w: int):
    """``normalised_grid`` on the device, cached per camera object, size and array module."""
    key = (id(camera), h, w, xp.__name__)
    hit = _GRIDS.get(key)
    if hit is not None and hit[0] is camera:
        return hit[1]
    grid = xp.asarray(normalised_grid(camera, h, w))
    if len(_GRIDS) > 32:
        _GRIDS.clear()
    _GRIDS[key] = (camera, grid)
    return grid


def _scatter_min(xp, buf, idx, val):
    if xp is np:
        np.minimum.at(buf, idx, val)
    else:
        import cupyx

        cupyx.scatter_min(buf, idx, val)


def _splat_keys(xp, grid, depth, skip, rot, trans, cam: CameraModel, src_f: float, max_rad: int, near: float):
    """(points that land near the view, z-buffer keys (H*W,) uint64: depth bits << 32 | source index)."""
    ht, wt = cam.height, cam.width
    z32 = depth.ravel()
    src = xp.flatnonzero((z32 > 0) & ~skip.ravel())
    z32 = z32[src]
    g = grid.reshape(-1, 2)[src]
    # as novel._splat: x, y in float32 (grid * z), the transform and projection in float64
    x = (g[:, 0] * z32).astype(np.float64)
    y = (g[:, 1] * z32).astype(np.float64)
    z = z32.astype(np.float64)
    px = rot[0][0] * x + rot[0][1] * y + rot[0][2] * z + trans[0]
    py = rot[1][0] * x + rot[1][1] * y + rot[1][2] * z + trans[1]
    pz = rot[2][0] * x + rot[2][1] * y + rot[2][2] * z + trans[2]
    front = pz > near
    src, z, px, py, pz = src[front], z[front], px[front], py[front], pz[front]
    u = cam.fx * px / pz + cam.cx
    v = cam.fy * py / pz + cam.cy
    near_view = (
        (u >= -0.5 - max_rad) & (v >= -0.5 - max_rad) & (u < wt - 0.5 + max_rad) & (v < ht - 0.5 + max_rad)
    )
    src, z, pz, u, v = src[near_view], z[near_view], pz[near_view], u[near_view], v[near_view]
    n = int(src.size)
    keys = xp.full(ht * wt, _EMPTY, np.uint64)
    if n == 0:
        return 0, keys
    rad = xp.minimum((((cam.fx / src_f) * z / pz) * 0.5 + 0.25).astype(np.int64), max_rad)
    ioff = max_rad + 64  # u + 0.5 + ioff > 0 for every u kept, so truncation floors it
    ui = (u + 0.5 + float(ioff)).astype(np.int64) - ioff
    vi = (v + 0.5 + float(ioff)).astype(np.int64) - ioff
    bits = pz.astype(_F32).view(np.uint32).astype(np.uint64)  # pz > near > 0: bits order like the values
    key = (bits << np.uint64(32)) | src.astype(np.uint64)
    max_r = int(rad.max())
    for dv in range(-max_r, max_r + 1):
        for du in range(-max_r, max_r + 1):
            m = max(abs(dv), abs(du))
            uu, vv = ui + du, vi + dv
            ok = (uu >= 0) & (uu < wt) & (vv >= 0) & (vv < ht)
            if m:
                ok &= rad >= m
            _scatter_min(xp, keys, (vv * wt + uu)[ok], key[ok])
    return n, keys


SPLAT_SOURCE = r"""
// novel._splat with the z-buffer keys of _splat_keys: one source pixel per i, its square of atomicMin writes
extern "C" __global__ void tv_splat(const float* grid, const float* depth, const bool* skip, const double* m,
                                    double fx, double fy, double cx, double cy, double kf, int max_rad,
                                    double near_m, int hs, int ws, int ht, int wt,
                                    unsigned long long* keys, int* count) {
    TV_FOR_EACH(i, (long long)hs * ws) {
        float z = depth[i];
        if (!(z > 0.0f) || skip[i]) continue;
        float x32 = grid[2 * i] * z, y32 = grid[2 * i + 1] * z;
        double x = x32, y = y32, zz = z;
        double px = m[0] * x + m[1] * y + m[2] * zz + m[3];
        double py = m[4] * x + m[5] * y + m[6] * zz + m[7];
        double pz = m[8] * x + m[9] * y + m[10] * zz + m[11];
        if (!(pz > near_m)) continue;
        double u = fx * px / pz + cx, v = fy * py / pz + cy;
        if (u < -0.5 - max_rad || v < -0.5 - max_rad || u >= wt - 0.5 + max_rad || v >= ht - 0.5 + max_rad)
            continue;
        atomicAdd(count, 1);
        int rad = (int)((kf * zz / pz) * 0.5 + 0.25);
        if (rad > max_rad) rad = max_rad;
        int ioff = max_rad + 64;
        int ui = (int)(u + 0.5 + (double)ioff) - ioff, vi = (int)(v + 0.5 + (double)ioff) - ioff;
        unsigned long long key = ((unsigned long long)__float_as_uint((float)pz) << 32) | (unsigned long long)i;
        int v0 = max(vi - rad, 0), v1 = min(vi + rad + 1, ht), u0 = max(ui - rad, 0), u1 = min(ui + rad + 1, wt);
        for (int vv = v0; vv < v1; ++vv)
            for (int uu = u0; uu < u1; ++uu) atomicMin(&keys[(long long)vv * wt + uu], key);
    }
}
"""


def _splat_keys_fused(xp, grid, depth, skip, rot, trans, cam: CameraModel, src_f, max_rad: int, near: float):
    """:func:`_splat_keys` as one kernel (:data:`SPLAT_SOURCE`; opt-in, see ``depth.gpu.FUSED_KERNELS``)."""
    from teleview.depth import _cuda

    hs, ws = depth.shape
    m = xp.asarray(np.array([[*rot[k], trans[k]] for k in range(3)], np.float64).ravel())
    keys = xp.full(cam.height * cam.width, _EMPTY, np.uint64)
    count = xp.zeros(1, np.int32)
    f64, i32 = np.float64, np.int32
    args = (
        xp.ascontiguousarray(grid, dtype=_F32),
        xp.ascontiguousarray(depth, dtype=_F32),
        xp.ascontiguousarray(skip, dtype=np.bool_),
        m,
        f64(cam.fx),
        f64(cam.fy),
        f64(cam.cx),
        f64(cam.cy),
        f64(cam.fx / src_f),
        i32(max_rad),
        f64(near),
        i32(hs),
        i32(ws),
        i32(cam.height),
        i32(cam.width),
        keys,
        count,
    )
    _cuda.launch(SPLAT_SOURCE, "tv_splat", hs * ws, args)
    return int(count[0]), keys


def _merge(xp, keys, colours, weights, rel: float, h: int, w: int):
    """``novel._merge``: nearest depth per pixel and the weighted mean colour of the cameras near it."""
    hit = [k != _EMPTY for k in keys]
    zs = [
        xp.where(hh, (k >> np.uint64(32)).astype(np.uint32).view(_F32), _F32(np.inf))
        for k, hh in zip(keys, hit, strict=True)
    ]
    zmin = zs[0]
    for zi in zs[1:]:
        zmin = xp.minimum(zmin, zi)
    seen = xp.isfinite(zmin)
    lim = zmin.astype(np.float64) * (1.0 + rel)
    sw = xp.zeros(h * w, np.float64)
    acc = xp.zeros((h * w, 3), np.float64)
    for k, hh, zi, col, wi in zip(keys, hit, zs, colours, weights, strict=True):
        sel = hh & (zi.astype(np.float64) <= lim)
        idx = xp.where(sel, k & np.uint64(0xFFFFFFFF), np.uint64(0)).astype(np.int64)
        c = col.reshape(-1, 3)[idx].astype(np.float64)
        sw = sw + xp.where(sel, wi, 0.0)
        acc = acc + xp.where(sel[:, None], wi * c, 0.0)
    mean = acc / xp.where(seen, sw, 1.0)[:, None] + 0.5
    image = xp.where(seen[:, None], xp.minimum(255.0, mean), 0.0).astype(np.uint8).reshape(h, w, 3)
    depth = xp.where(seen, zmin, _F32(0)).reshape(h, w)
    return image, depth


# -- far-biased push-pull hole filling, the arithmetic of novel.fill_holes (uint8 colour) ----------------------
def _phases(xp, a):
    h, w = a.shape[:2]
    if h % 2 or w % 2:
        a = xp.pad(a, [(0, h % 2), (0, w % 2)] + [(0, 0)] * (a.ndim - 2))
    return a[0::2, 0::2], a[0::2, 1::2], a[1::2, 0::2], a[1::2, 1::2]


def _push_colour(xp, img, wgt):
    """``novel._push_colour``: float32 weighted sums, float64 weight sums, in the numba loop's order."""
    ws, cs = _phases(xp, wgt), _phases(xp, img)
    acc, sw = None, None
    for k in range(4):
        known = ws[k] > 0
        term = xp.where(known[..., None], ws[k][..., None] * cs[k], _F32(0)).astype(_F32)
        wk = xp.where(known, ws[k], _F32(0)).astype(np.float64)
        acc, sw = (term, wk) if k == 0 else (acc + term, sw + wk)
    has = sw > 0
    out = xp.where(has[..., None], acc.astype(np.float64) / xp.where(has, sw, 1.0)[..., None], 0.0)
    ow = xp.where(has, xp.where(sw < 4.0, sw / 4.0, 1.0), 0.0)
    return out.astype(_F32), ow.astype(_F32)


def _bilinear_parents(xp, n_fine: int, n_coarse: int, scale: float = 0.5):
    """Per fine row (or column): (clipped index, inside, bilinear weight) of its two coarse parents."""
    y = (xp.arange(n_fine, dtype=np.float64) + 0.5) * scale - 0.5
    i0 = xp.floor(y).astype(np.int64)
    out = []
    for k in (0, 1):
        i = i0 + k
        out.append((xp.clip(i, 0, n_coarse - 1), (i >= 0) & (i < n_coarse), 1.0 - xp.abs(i - y)))
    return out


def _pull_sums(xp, coarse, coarse_w, h: int, w: int):
    """Bilinear sums over the known coarse parents of each fine pixel (weights bilinear + 1e-3, float64)."""
    hc, wc = coarse_w.shape
    rows, cols = _bilinear_parents(xp, h, hc), _bilinear_parents(xp, w, wc)
    sw = xp.zeros((h, w), np.float64)
    acc = xp.zeros((h, w, coarse.shape[2]), np.float64)
    for ri, rin, wy in rows:
        for ci, cin, wx in cols:
            rr, cc = ri[:, None], ci[None, :]
            ok = rin[:, None] & cin[None, :] & (coarse_w[rr, cc] > 0)
            ws = wy[:, None] * wx[None, :] + 1e-3
            sw = sw + xp.where(ok, ws, 0.0)
            acc = acc + xp.where(ok[..., None], ws[..., None] * coarse[rr, cc].astype(np.float64), 0.0)
    return sw, acc


def _pull_colour(xp, img, wgt, coarse, coarse_w):
    """``novel._pull_colour`` (returns new arrays instead of writing in place)."""
    h, w = wgt.shape
    sw, acc = _pull_sums(xp, coarse, coarse_w, h, w)
    fill = (wgt <= 0) & (sw > 0)
    val = (acc / xp.where(sw > 0, sw, 1.0)[..., None]).astype(_F32)
    return xp.where(fill[..., None], val, img), xp.where(fill, _F32(1e-6), wgt)


def fill_holes(image, known, depth=None, xp=None):
    """``novel.fill_holes`` for (H, W, 3) uint8 colour: fill where ``known`` is False by push-pull, the far side
    weighted up with ``depth`` (weights 0.05 + (z / z_max)^2). Arrays of ``xp``; returns uint8 of ``xp``."""
    xp = array_module(xp)
    if not bool(known.any()):
        return image
    if depth is None:
        wgt = xp.where(known, _F32(1), _F32(0))
    else:
        zmax = float(xp.where(known, depth, _F32(0)).max())
        if zmax > 0:
            q = depth.astype(np.float64) / zmax
            wgt = xp.where(known, 0.05 + q * q, 0.0).astype(_F32)
        else:
            wgt = xp.where(known, _F32(1), _F32(0))
    levels = [_push_colour(xp, image, wgt)]
    while min(levels[-1][1].shape) > 1:
        levels.append(_push_colour(xp, *levels[-1]))
    for lvl in range(len(levels) - 2, -1, -1):
        levels[lvl] = _pull_colour(xp, *levels[lvl], *levels[lvl + 1])
    h, w = known.shape
    sw, acc = _pull_sums(xp, levels[0][0], levels[0][1], h, w)
    fill = ~known & (sw > 0)
    val = xp.minimum(255.0, acc / xp.where(sw > 0, sw, 1.0)[..., None] + 0.5).astype(np.uint8)
    return xp.where(fill[..., None], val, image)


def _half(xp, image, covered, depth):
    """Downsampling to ((h + 1) // 2, (w + 1) // 2) as OpenCV does it in ``novel.render``: area for colour and
    coverage (known where all of a cell is), nearest (top-left) for depth. Even sizes: OpenCV's exact 2x fast
    path; odd sizes: area weights as matrices (OpenCV's general area resampling, to its rounding)."""
    h, w = covered.shape
    if h % 2 == 0 and w % 2 == 0:
        c = [a.astype(np.int32) for a in _phases(xp, image)]
        small = ((c[0] + c[1] + c[2] + c[3] + 2) >> 2).astype(np.uint8)
        k = _phases(xp, covered)
        return small, k[0] & k[1] & k[2] & k[3], depth[0::2, 0::2]
    hs, ws = (h + 1) // 2, (w + 1) // 2
    mr, mc = _area_matrix(xp, h, hs), _area_matrix(xp, w, ws)
    rows = (mr @ image.astype(np.float64).reshape(h, w * 3)).reshape(hs, w, 3)
    small = xp.einsum("lk,ikc->ilc", mc, rows)
    small = xp.clip(xp.rint(small), 0, 255).astype(np.uint8)
    known = (mr @ covered.astype(np.float64) @ mc.T) > 0.99
    ri = xp.minimum(xp.floor(xp.arange(hs) * (h / hs)).astype(np.int64), h - 1)
    ci = xp.minimum(xp.floor(xp.arange(ws) * (w / ws)).astype(np.int64), w - 1)
    return small, known, depth[ri[:, None], ci[None, :]]


def _area_matrix(xp, n_src: int, n_dst: int):
    """(n_dst, n_src) area weights: destination cell d covers [d s, (d + 1) s) of the source, s = n_src / n_dst."""
    s = n_src / n_dst
    lo = np.arange(n_dst)[:, None] * s
    k = np.arange(n_src)[None, :]
    overlap = np.clip(np.minimum(lo + s, k + 1) - np.maximum(lo, k), 0, None)
    return xp.asarray(overlap / s)


def _up2(xp, small, h: int, w: int):
    """Bilinear upsampling of ``small`` to (h, w) (pixel centres, clamped border), rounded half up."""
    rows = _bilinear_parents(xp, h, small.shape[0], small.shape[0] / h)
    cols = _bilinear_parents(xp, w, small.shape[1], small.shape[1] / w)
    acc = xp.zeros((h, w, small.shape[2]), np.float64)
    for ri, _, wy in rows:
        for ci, _, wx in cols:
            # an outside parent is the clamped edge one, with its bilinear weight (the row/column sums stay 1)
            acc = acc + (wy[:, None] * wx[None, :])[..., None] * small[ri[:, None], ci[None, :]].astype(
                np.float64
            )
    return xp.floor(acc + 0.5).astype(np.uint8)


def render(
    rig: Rig,
    frames: Mapping[str, object],
    depths: Mapping[str, object],
    camera: CameraModel,
    config: RenderConfig = RenderConfig(),
    skip: Mapping[str, object] | None = None,
    xp=None,
    to_host: bool = True,
) -> RenderResult:
    """``views.render`` on the GPU path: the virtual pinhole ``camera`` (pose = rig_from_camera) from ``frames``
    (Frame or (H, W, 3) uint8 per camera name) and dense ``depths`` ((h, w) float32 metres per camera name).
    ``skip`` marks source pixels (at depth resolution) not to splat. Cameras missing a frame or a depth are left
    out. ``xp``: see :func:`teleview.depth.gpu.array_module`; ``to_host=False`` keeps CuPy arrays in the result.
    """
    xp = array_module(xp)
    h, w = camera.height, camera.width
    names = [n for n in frames if n in depths and n in rig.cameras and frames[n] is not None]
    target_from_rig = camera.camera_from_world
    keys, colours, weights = [], [], []
    used = 0
    for name in names:
        src_cam = rig.camera(name)
        d = xp.ascontiguousarray(xp.asarray(depths[name], dtype=_F32))
        hs, ws = d.shape
        fr = frames[name]
        img = fr.image if hasattr(fr, "image") else fr
        if tuple(img.shape[:2]) != (hs, ws):
            img = resize_to(asnumpy(img), hs, ws)
        img = xp.ascontiguousarray(xp.asarray(img, dtype=np.uint8))
        sk = (
            xp.zeros((hs, ws), np.bool_)
            if skip is None or name not in skip
            else xp.asarray(skip[name]).astype(np.bool_)
        )
        t = target_from_rig @ src_cam.world_from_camera
        splat = _splat_keys_fused if _dgpu._fused(xp) else _splat_keys
        n, k = splat(
            xp,
            _device_grid(xp, src_cam, hs, ws),
            d,
            sk,
            [[float(v) for v in row] for row in t[:3, :3]],  # Python floats: host scalars for any xp
            [float(v) for v in t[:3, 3]],
            camera,
            src_cam.fx * ws / src_cam.width,
            int(config.max_splat_radius_px),
            float(config.near_m),
        )
        used += int(n > 0)
        keys.append(k)
        colours.append(img)
        weights.append(1.0 / (0.05 + float(np.linalg.norm(src_cam.centre_in_world - camera.centre_in_world))))
    if keys:
        image, depth = _merge(xp, keys, colours, weights, float(config.blend_rel_depth), h, w)
    else:
        image, depth = xp.zeros((h, w, 3), np.uint8), xp.zeros((h, w), _F32)
    covered = depth > 0
    n_holes = int(h * w - int(xp.count_nonzero(covered)))
    if config.fill_holes and 0 < n_holes < h * w:
        if n_holes > 0.25 * h * w and min(h, w) >= 64:
            # mostly holes (a view far from every camera): fill at half resolution, as novel.render does
            small, known_s, depth_s = _half(xp, image, covered, depth)
            up = _up2(xp, fill_holes(small, known_s, depth_s, xp=xp), h, w)
            image = xp.where(covered[..., None], image, up)
        else:
            image = fill_holes(image, covered, depth, xp=xp)
    if to_host:
        image, depth, covered = asnumpy(image), asnumpy(depth), asnumpy(covered)
    return RenderResult(image, depth, covered, n_holes, used)


def resolve_backend(backend: str) -> str:
    """ "cpu" or "gpu" for a PipelineConfig.backend value."""
    if backend not in ("auto", "cpu", "gpu"):
        raise ValueError(f"PipelineConfig.backend must be 'auto', 'cpu' or 'gpu', got {backend!r}")
    if backend == "cpu":
        return "cpu"
    present = _dgpu.available()
    if backend == "gpu" and not present:
        raise ValueError(
            "PipelineConfig.backend='gpu' needs CuPy and a CUDA device (pip install -e '.[gpu]'); "
            "none was found: use backend='auto' or 'cpu'"
        )
    return "gpu" if present else "cpu"
