"""Novel views: any virtual pinhole camera rendered from the rig's cameras and their dense depth.

Each source pixel with depth is lifted to 3D (camera frame, depth along z), moved into the virtual camera and
splatted with a z-buffer; the splat grows with the magnification so surfaces seen closer than in the source stay
closed. Cameras are merged visibility-aware: per pixel only the cameras whose surface lies within
``blend_rel_depth`` of the nearest one are blended, weighted by how close each camera centre is to the virtual one.
Holes (disocclusions and cracks) are filled by a push-pull pyramid biased towards the far side (a hole opens
behind a near object, so what shows through it is background). The virtual camera's distortion is ignored.
"""

from __future__ import annotations

import itertools
from collections.abc import Mapping
from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from teleview.geometry import CameraModel, look_at, normalised_grid, resize_to
from teleview.rig import Rig

__all__ = [
    "RenderConfig",
    "RenderResult",
    "Splat",
    "render",
    "splat_camera",
    "compose",
    "fill_holes",
    "default_novel_cameras",
]


@dataclass(frozen=True)
class RenderConfig:
    """``blend_rel_depth``: relative depth band around the nearest surface within which cameras are blended;
    ``max_splat_radius_px``: largest splat half-size; ``fill_holes``: fill what no camera sees."""

    blend_rel_depth: float = 0.03
    max_splat_radius_px: int = 2
    near_m: float = 0.05
    fill_holes: bool = True


@dataclass(frozen=True, eq=False)
class RenderResult:
    """``image`` (H, W, 3) uint8, ``depth`` (H, W) float32 metres (0 = none), ``covered`` (H, W) bool pixels some
    camera sees (before hole filling), ``n_holes`` pixels filled, ``n_cameras`` cameras that contributed."""

    image: np.ndarray
    depth: np.ndarray
    covered: np.ndarray
    n_holes: int
    n_cameras: int


@njit(cache=True, nogil=True)
def _splat(grid, depth, colour, skip, rot, trans, fx, fy, cx, cy, src_f, max_rad, near, zbuf, cbuf, winner):
    """Z-buffered splats of the source pixels into (zbuf, cbuf, and in ``winner`` the flat index of the source
    pixel each target pixel shows, -1 where none); returns the points that land near the view.
    Pixel index floor(u + 0.5), as an int() of a positive number; half-size 0 (the usual
    case at equal resolutions) writes one pixel without the square loop."""
    hs, ws = depth.shape
    ht, wt = zbuf.shape
    lo_u = -0.5 - max_rad
    hi_u = wt - 0.5 + max_rad
    lo_v = -0.5 - max_rad
    hi_v = ht - 0.5 + max_rad
    kf = fx / src_f
    ioff = max_rad + 64  # u + 0.5 + ioff > 0 for every u kept, so int() floors it
    off = float(ioff)
    n = 0
    for r in range(hs):
        for c in range(ws):
            z = depth[r, c]
            if z <= 0.0 or skip[r, c]:
                continue
            x = grid[r, c, 0] * z
            y = grid[r, c, 1] * z
            px = rot[0, 0] * x + rot[0, 1] * y + rot[0, 2] * z + trans[0]
            py = rot[1, 0] * x + rot[1, 1] * y + rot[1, 2] * z + trans[1]
            pz = rot[2, 0] * x + rot[2, 1] * y + rot[2, 2] * z + trans[2]
            if pz <= near:
                continue
            u = fx * px / pz + cx
            v = fy * py / pz + cy
            if u < lo_u or v < lo_v or u >= hi_u or v >= hi_v:
                continue
            n += 1
            rad = int((kf * z / pz) * 0.5 + 0.25)
            if rad > max_rad:
                rad = max_rad
            ui = int(u + 0.5 + off) - ioff
            vi = int(v + 0.5 + off) - ioff
            if rad == 0:
                if ui >= 0 and ui < wt and vi >= 0 and vi < ht and pz < zbuf[vi, ui]:
                    zbuf[vi, ui] = pz
                    cbuf[vi, ui, 0] = colour[r, c, 0]
                    cbuf[vi, ui, 1] = colour[r, c, 1]
                    cbuf[vi, ui, 2] = colour[r, c, 2]
                    winner[vi, ui] = r * ws + c
                continue
            for vv in range(max(vi - rad, 0), min(vi + rad + 1, ht)):
                for uu in range(max(ui - rad, 0), min(ui + rad + 1, wt)):
                    if pz < zbuf[vv, uu]:
                        zbuf[vv, uu] = pz
                        cbuf[vv, uu, 0] = colour[r, c, 0]
                        cbuf[vv, uu, 1] = colour[r, c, 1]
                        cbuf[vv, uu, 2] = colour[r, c, 2]
                        winner[vv, uu] = r * ws + c
    return n


@njit(cache=True, nogil=True)
def _merge(zbufs, cbufs, weights, rel, out_img, out_depth):
    k, h, w = zbufs.shape
    for r in range(h):
        for c in range(w):
            zmin = np.inf
            for i in range(k):
                if zbufs[i, r, c] < zmin:
                    zmin = zbufs[i, r, c]
            if not np.isfinite(zmin):
                out_depth[r, c] = 0.0
                continue
            lim = zmin * (1.0 + rel)
            sw = 0.0
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            for i in range(k):
                if zbufs[i, r, c] <= lim:
                    wi = weights[i]
                    sw += wi
                    s0 += wi * cbufs[i, r, c, 0]
                    s1 += wi * cbufs[i, r, c, 1]
                    s2 += wi * cbufs[i, r, c, 2]
            out_img[r, c, 0] = np.uint8(min(255.0, s0 / sw + 0.5))
            out_img[r, c, 1] = np.uint8(min(255.0, s1 / sw + 0.5))
            out_img[r, c, 2] = np.uint8(min(255.0, s2 / sw + 0.5))
            out_depth[r, c] = zmin


@njit(cache=True, nogil=True)
def _blend_map(zbufs, winners, rel, src, sw, weights):
    """Which source pixels :func:`_merge` blends into each view pixel (``src`` (K, H, W) linear index, -1 none)
    and their weight sum ``sw`` (0: nothing), for views whose geometry is unchanged from frame to frame."""
    k, h, w = zbufs.shape
    for r in range(h):
        for c in range(w):
            zmin = np.inf
            for i in range(k):
                if zbufs[i, r, c] < zmin:
                    zmin = zbufs[i, r, c]
            s = 0.0
            for i in range(k):
                src[i, r, c] = -1
                if np.isfinite(zmin) and zbufs[i, r, c] <= zmin * (1.0 + rel):
                    src[i, r, c] = winners[i, r, c]
                    s += weights[i]
            sw[r, c] = s


@njit(cache=True, nogil=True)
def _blend_gather(src, sw, weights, colours, out_img):
    """``_merge``'s colours from a :func:`_blend_map`: the same sums in the same order, so the same bytes.
    ``colours``: (K, hs * ws, 3) each source's frame at depth resolution, flattened."""
    k, h, w = src.shape
    for r in range(h):
        for c in range(w):
            if sw[r, c] == 0.0:
                continue
            s0 = 0.0
            s1 = 0.0
            s2 = 0.0
            for i in range(k):
                j = src[i, r, c]
                if j >= 0:
                    wi = weights[i]
                    s0 += wi * colours[i, j, 0]
                    s1 += wi * colours[i, j, 1]
                    s2 += wi * colours[i, j, 2]
            out_img[r, c, 0] = np.uint8(min(255.0, s0 / sw[r, c] + 0.5))
            out_img[r, c, 1] = np.uint8(min(255.0, s1 / sw[r, c] + 0.5))
            out_img[r, c, 2] = np.uint8(min(255.0, s2 / sw[r, c] + 0.5))


@njit(cache=True, nogil=True)
def _push_colour(img, wgt):
    h, w, ch = img.shape
    h2, w2 = (h + 1) // 2, (w + 1) // 2
    out = np.zeros((h2, w2, ch), np.float32)
    ow = np.zeros((h2, w2), np.float32)
    for r in range(h2):
        for c in range(w2):
            sw = 0.0
            for dr in range(2):
                rr = 2 * r + dr
                if rr >= h:
                    continue
                for dc in range(2):
                    cc = 2 * c + dc
                    if cc >= w:
                        continue
                    wv = wgt[rr, cc]
                    if wv > 0:
                        sw += wv
                        for k in range(ch):
                            out[r, c, k] += wv * img[rr, cc, k]
            if sw > 0:
                for k in range(ch):
                    out[r, c, k] /= sw
                # the parent cell counts as known; its weight keeps the far bias of what it holds
                ow[r, c] = sw / 4.0 if sw < 4.0 else 1.0
    return out, ow


@njit(cache=True, nogil=True, inline="always")
def _from_parents(coarse, coarse_w, r, c, ch):
    """Bilinear mean of the known coarse parents of fine pixel (r, c): (weight sum, channel 0, 1, 2)."""
    hc, wc = coarse_w.shape
    yr = (r + 0.5) * 0.5 - 0.5
    xc = (c + 0.5) * 0.5 - 0.5
    r0 = int(np.floor(yr))
    c0 = int(np.floor(xc))
    sw = 0.0
    a0 = 0.0
    a1 = 0.0
    a2 = 0.0
    for dr in range(2):
        rr = r0 + dr
        if rr < 0 or rr >= hc:
            continue
        for dc in range(2):
            cc = c0 + dc
            if cc < 0 or cc >= wc or coarse_w[rr, cc] <= 0:
                continue
            ws = (1.0 - abs(rr - yr)) * (1.0 - abs(cc - xc)) + 1e-3
            sw += ws
            a0 += ws * coarse[rr, cc, 0]
            if ch > 1:
                a1 += ws * coarse[rr, cc, 1]
                a2 += ws * coarse[rr, cc, 2]
    return sw, a0, a1, a2


@njit(cache=True, nogil=True)
def _pull_colour(img, wgt, coarse, coarse_w):
    h, w, ch = img.shape
    for r in range(h):
        for c in range(w):
            if wgt[r, c] > 0:
                continue
            sw, a0, a1, a2 = _from_parents(coarse, coarse_w, r, c, ch)
            if sw > 0:
                img[r, c, 0] = a0 / sw
                if ch > 1:
                    img[r, c, 1] = a1 / sw
                    img[r, c, 2] = a2 / sw
                wgt[r, c] = 1e-6


@njit(cache=True, nogil=True)
def _level0_weights(known, depth, use_depth):
    h, w = known.shape
    wgt = np.zeros((h, w), np.float32)
    zmax = 0.0
    if use_depth:
        for r in range(h):
            for c in range(w):
                if known[r, c] and depth[r, c] > zmax:
                    zmax = depth[r, c]
    for r in range(h):
        for c in range(w):
            if known[r, c]:
                if use_depth and zmax > 0:
                    q = depth[r, c] / zmax
                    wgt[r, c] = 0.05 + q * q
                else:
                    wgt[r, c] = 1.0
    return wgt


@njit(cache=True, nogil=True)
def _pull_into_u8(out, known, coarse, coarse_w):
    """Fill the unknown pixels of ``out`` (uint8, in place) from the coarser level (bilinear, known parents)."""
    h, w, ch = out.shape
    for r in range(h):
        for c in range(w):
            if known[r, c]:
                continue
            sw, a0, a1, a2 = _from_parents(coarse, coarse_w, r, c, 3)
            if sw > 0:
                out[r, c, 0] = np.uint8(min(255.0, a0 / sw + 0.5))
                out[r, c, 1] = np.uint8(min(255.0, a1 / sw + 0.5))
                out[r, c, 2] = np.uint8(min(255.0, a2 / sw + 0.5))


def fill_holes(image: np.ndarray, known: np.ndarray, depth: np.ndarray | None = None) -> np.ndarray:
    """Fill the pixels where ``known`` is False by push-pull; with ``depth`` the far side wins (weights ~ z^2).

    ``image`` (H, W, 3) or (H, W) uint8 or float32; returns the same dtype. Nothing known: returned unchanged.
    """
    known = np.ascontiguousarray(known, dtype=np.bool_)
    if not known.any():
        return image
    dz = np.zeros((1, 1), np.float32) if depth is None else np.ascontiguousarray(depth, dtype=np.float32)
    wgt = _level0_weights(known, dz, depth is not None)
    if image.dtype == np.uint8 and image.ndim == 3 and image.shape[2] == 3:
        # uint8 colour (the per-frame case): level 0 is read and written as uint8, no full-size float copy
        img = np.ascontiguousarray(image)
        levels = [_push_colour(img, wgt)]
        while min(levels[-1][1].shape) > 1:
            levels.append(_push_colour(*levels[-1]))
        for lvl in range(len(levels) - 2, -1, -1):
            a, w = levels[lvl]
            _pull_colour(a, w, levels[lvl + 1][0], levels[lvl + 1][1])
        out = img.copy()
        _pull_into_u8(out, known, levels[0][0], levels[0][1])
        return out
    src = np.ascontiguousarray(image, dtype=np.float32)
    squeeze = src.ndim == 2
    if squeeze:
        src = src[..., None]
    levels = [(src.copy(), wgt)]
    while min(levels[-1][1].shape) > 1:
        levels.append(_push_colour(*levels[-1]))
    for lvl in range(len(levels) - 2, -1, -1):
        a, w = levels[lvl]
        _pull_colour(a, w, levels[lvl + 1][0], levels[lvl + 1][1])
    out = levels[0][0]
    if squeeze:
        out = out[..., 0]
    return out.astype(image.dtype)


#: versions of splat cache entries (a new splat is a new version), so a kept blend map knows what it was made from
_VERSIONS = itertools.count()


def _view_key(camera: CameraModel, src_cam: CameraModel, config: RenderConfig) -> tuple:
    """What a splat of ``src_cam`` into ``camera`` depends on besides the depth, the skip mask and the colours."""
    return (
        camera.width,
        camera.height,
        camera.K.tobytes(),
        camera.camera_from_world.tobytes(),
        src_cam.camera_from_world.tobytes(),
        config,
    )


def _image_of(frame) -> np.ndarray:
    return frame.image if hasattr(frame, "image") else np.asarray(frame)


@dataclass(frozen=True, eq=False)
class Splat:
    """One source camera splatted into a virtual camera: ``zbuf`` (H, W) float32 metres (inf = nothing),
    ``cbuf`` (H, W, 3) uint8, the camera's blend ``weight`` and ``n_points`` that landed near the view."""

    zbuf: np.ndarray
    cbuf: np.ndarray
    weight: float
    n_points: int


def splat_camera(
    rig: Rig,
    name: str,
    frame: object,
    depth: np.ndarray,
    camera: CameraModel,
    config: RenderConfig = RenderConfig(),
    skip: np.ndarray | None = None,
    out: tuple[np.ndarray, np.ndarray] | None = None,
    cache: dict | None = None,
) -> Splat:
    """Splat the rig camera ``name`` (``frame``: Frame or (H, W, 3) uint8; ``depth``: (h, w) float32 metres, the
    image is resampled to it; ``skip``: (h, w) bool source pixels left out) into the virtual ``camera``.
    ``out``: (zbuf, cbuf) buffers of the view's size to write into (reset here), e.g. slices of one stack.

    ``cache``: a dict kept by the caller between frames. Where it holds this camera's splat for the same
    ``depth`` and ``skip`` objects (so never edit them in place), the same view pose and intrinsics and the same
    config, only the colours are looked up again (which source pixel each view pixel shows is unchanged); the
    result is the one a full splat gives."""
    h, w = camera.height, camera.width
    if out is None:
        zbuf = np.full((h, w), np.inf, np.float32)
        cbuf = np.zeros((h, w, 3), np.uint8)
    else:
        zbuf, cbuf = out
    src_cam = rig.camera(name)
    d = np.ascontiguousarray(depth, dtype=np.float32)
    hs, ws = d.shape
    img = np.ascontiguousarray(resize_to(_image_of(frame), hs, ws))
    weight = 1.0 / (0.05 + float(np.linalg.norm(src_cam.centre_in_world - camera.centre_in_world)))
    view_key = _view_key(camera, src_cam, config)
    hit = cache.get(name) if cache is not None else None
    if hit is not None and hit["depth"] is depth and hit["skip"] is skip and hit["view"] == view_key:
        np.copyto(zbuf, hit["zbuf"])
        win = hit["winner"]  # the colour of each view pixel's winning source pixel (0 where none)
        np.copyto(cbuf, img.reshape(-1, 3)[np.maximum(win, 0)])
        cbuf[win < 0] = 0
        return Splat(zbuf, cbuf, weight, hit["n"])
    zbuf.fill(np.inf)
    cbuf.fill(0)
    winner = np.full((h, w), -1, np.int32)
    grid = normalised_grid(src_cam, hs, ws)
    t = camera.camera_from_world @ src_cam.world_from_camera
    sk = np.zeros((hs, ws), np.bool_) if skip is None else np.ascontiguousarray(skip, dtype=np.bool_)
    src_f = src_cam.fx * ws / src_cam.width
    n = _splat(
        grid,
        d,
        img,
        sk,
        np.ascontiguousarray(t[:3, :3]),
        np.ascontiguousarray(t[:3, 3]),
        camera.fx,
        camera.fy,
        camera.cx,
        camera.cy,
        src_f,
        int(config.max_splat_radius_px),
        float(config.near_m),
        zbuf,
        cbuf,
        winner,
    )
    if cache is not None:
        cache[name] = {
            "depth": depth,
            "skip": skip,
            "view": view_key,
            "zbuf": zbuf.copy(),
            "winner": winner,
            "n": int(n),
            "weight": weight,
            "version": next(_VERSIONS),
        }
    return Splat(zbuf, cbuf, weight, int(n))


def _stacked(arrays: list[np.ndarray]) -> np.ndarray:
    """``np.stack(arrays)``, without the copy when they already are the slices of one stack, in order."""
    base = arrays[0].base
    if (
        isinstance(base, np.ndarray)
        and base.shape == (len(arrays),) + arrays[0].shape
        and base.flags.c_contiguous
        and all(a.base is base and a.ctypes.data == base[i].ctypes.data for i, a in enumerate(arrays))
    ):
        return base
    return np.stack(arrays)


def compose(splats: list[Splat], camera: CameraModel, config: RenderConfig = RenderConfig()) -> RenderResult:
    """Merge the cameras' splats into the view (visibility-aware blending) and fill its holes."""
    h, w = camera.height, camera.width
    if splats:
        zbufs = _stacked([s.zbuf for s in splats])
        cbufs = _stacked([s.cbuf for s in splats])
        weights = np.array([s.weight for s in splats], np.float64)
    else:
        zbufs = np.full((1, h, w), np.inf, np.float32)
        cbufs = np.zeros((1, h, w, 3), np.uint8)
        weights = np.ones(1, np.float64)
    image = np.zeros((h, w, 3), np.uint8)
    depth = np.zeros((h, w), np.float32)
    _merge(zbufs, cbufs, weights, float(config.blend_rel_depth), image, depth)
    covered = depth > 0
    return _finish(image, depth, covered, camera, config, sum(int(s.n_points > 0) for s in splats))


def _finish(image, depth, covered, camera: CameraModel, config: RenderConfig, n_cameras: int) -> RenderResult:
    """Fill the merged view's holes."""
    h, w = camera.height, camera.width
    n_holes = int(h * w - np.count_nonzero(covered))
    if config.fill_holes and 0 < n_holes < h * w:
        if n_holes > 0.25 * h * w and min(h, w) >= 64:
            # mostly holes (a view far from every camera): fill at half resolution, the fill is smooth anyway
            hs, ws = (h + 1) // 2, (w + 1) // 2
            small = cv2.resize(image, (ws, hs), interpolation=cv2.INTER_AREA)
            known_s = cv2.resize(covered.astype(np.float32), (ws, hs), interpolation=cv2.INTER_AREA) > 0.99
            depth_s = cv2.resize(depth, (ws, hs), interpolation=cv2.INTER_NEAREST)
            up = cv2.resize(fill_holes(small, known_s, depth_s), (w, h), interpolation=cv2.INTER_LINEAR)
            cv2.copyTo(up, (~covered).view(np.uint8), image)  # the holes only (boolean indexing is slow)
        else:
            image = fill_holes(image, covered, depth)
    return RenderResult(image, depth, covered, n_holes, n_cameras)


def render(
    rig: Rig,
    frames: Mapping[str, object],
    depths: Mapping[str, np.ndarray],
    camera: CameraModel,
    config: RenderConfig = RenderConfig(),
    skip: Mapping[str, np.ndarray] | None = None,
    cache: dict | None = None,
) -> RenderResult:
    """Render the virtual pinhole ``camera`` (pose = rig_from_camera) from ``frames`` (Frame or (H, W, 3) uint8 per
    camera name) and dense ``depths`` ((h, w) float32 metres per camera name, any resolution: the image is
    resampled to it). ``skip`` marks source pixels (at depth resolution) not to splat (for example an occluder).
    Cameras missing a frame or a depth are left out; with none at all the view is black and nothing is covered.
    It is :func:`splat_camera` for each camera, then :func:`compose`. ``cache``: a dict the caller keeps for this
    view between frames (see :func:`splat_camera`).
    """
    names = [n for n in frames if n in depths and n in rig.cameras and frames[n] is not None]
    fast = _render_from_map(rig, frames, depths, camera, config, skip, cache, names)
    if fast is not None:
        return fast
    zbufs = np.empty((len(names), camera.height, camera.width), np.float32)
    cbufs = np.empty((len(names), camera.height, camera.width, 3), np.uint8)
    splats = [
        splat_camera(
            rig,
            n,
            frames[n],
            depths[n],
            camera,
            config,
            None if skip is None else skip.get(n),
            (zbufs[i], cbufs[i]),
            cache,
        )
        for i, n in enumerate(names)
    ]
    result = compose(splats, camera, config)
    if cache is not None and names and all(n in cache for n in names):
        _keep_map(cache, names, zbufs, config, result)
    return result


def _keep_map(cache: dict, names: list[str], zbufs: np.ndarray, config: RenderConfig, result) -> None:
    """Keep which source pixels blend into each view pixel, for the frames until the geometry changes."""
    entries = [cache[n] for n in names]
    winners = np.stack([e["winner"] for e in entries])
    weights = np.array([e["weight"] for e in entries], np.float64)
    for a in (result.depth, result.covered):
        a.setflags(write=False)  # handed out again with every frame of this geometry
    src = np.empty(winners.shape, np.int32)
    sw = np.empty(winners.shape[1:], np.float64)
    _blend_map(zbufs, winners, float(config.blend_rel_depth), src, sw, weights)
    cache["_map"] = {
        "entries": tuple(e["version"] for e in entries),
        "src": src,
        "sw": sw,
        "weights": weights,
        "depth": result.depth,
        "covered": result.covered,
        "n_cameras": result.n_cameras,
    }


def _render_from_map(rig, frames, depths, camera, config, skip, cache, names) -> RenderResult | None:
    """The view from the kept blend map when every camera's splat is still valid (same depth, skip, poses and
    config): a weighted gather of this frame's colours, then the hole fill; None when it must be splatted."""
    kept = cache.get("_map") if cache is not None else None
    if kept is None or not names:
        return None
    entries = [cache.get(n) for n in names]
    if any(e is None for e in entries) or tuple(e["version"] for e in entries) != kept["entries"]:
        return None
    colours = []
    for n, e in zip(names, entries, strict=True):
        sk = None if skip is None else skip.get(n)
        if (
            e["depth"] is not depths[n]
            or e["skip"] is not sk
            or e["view"] != _view_key(camera, rig.camera(n), config)
        ):
            return None
        hs, ws = depths[n].shape
        colours.append(resize_to(_image_of(frames[n]), hs, ws))
    if len({c.shape for c in colours}) != 1:
        return None
    image = np.zeros((camera.height, camera.width, 3), np.uint8)
    stacked = np.stack(colours)
    _blend_gather(kept["src"], kept["sw"], kept["weights"], stacked.reshape(len(colours), -1, 3), image)
    return _finish(image, kept["depth"], kept["covered"], camera, config, kept["n_cameras"])


def default_novel_cameras(rig: Rig, camera_a: str, scale: float = 0.5) -> dict[str, CameraModel]:
    """The two default virtual cameras, with camera A's intrinsics scaled by ``scale``.

    ``behind``: 4 m behind and 1.5 m above the cameras' mean centre, looking at a point 10 m ahead on the
    machine's axis at camera height; ``between``: at the cameras' mean centre with camera A's orientation.
    """
    base = rig.camera(camera_a).scaled(scale)
    centres = np.array([spec.model.centre_in_world for spec in rig.cameras.values()])
    mid = centres.mean(axis=0)
    fwd = rig.camera(camera_a).world_from_camera[:3, 2].copy()
    fwd[2] = 0.0
    n = np.linalg.norm(fwd)
    fwd = np.array([1.0, 0.0, 0.0]) if n < 1e-6 else fwd / n
    eye = mid - 4.0 * fwd + np.array([0.0, 0.0, 1.5])
    target = mid + 10.0 * fwd
    between = rig.camera(camera_a).world_from_camera.copy()
    between[:3, 3] = mid
    return {
        "behind": base.with_pose(look_at(eye, target)),
        "between": base.with_pose(between),
    }
