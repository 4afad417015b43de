"""Occluder removal (diminished reality): mask the occluder in camera A and refill it from camera B.

The occluder is a 3D region of the rig frame (``Rig.occluders``, boxes); where it is, in a scan's points and in a
camera's pixels, is :mod:`teleview.depth.occluders` (re-exported here). The masked pixels of A are lifted to 3D
through the depth of what lies behind the occluder (completed from the points outside the region), projected into B
and coloured from B where B sees that surface (B's own depth there is not nearer, and B's pixel is not occluder
itself). The refill is blended into A over a feathered seam; pixels B cannot
see are filled by push-pull from their surroundings and counted.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
from numba import njit

from teleview.depth.bands import run_in_bands
from teleview.depth.occluders import (
    OccluderConfig,
    box_silhouette,
    lidar_points_in_rig,
    occluder_mask,
    points_in_occluders,
)
from teleview.depth.projection import pixel_from_normalised
from teleview.geometry import CameraModel, normalised_grid

from .novel import fill_holes

__all__ = [
    "OccluderConfig",
    "OccluderResult",
    "points_in_occluders",
    "lidar_points_in_rig",
    "box_silhouette",
    "occluder_mask",
    "remove_occluder",
]


@dataclass(frozen=True, eq=False)
class OccluderResult:
    """``image`` the augmented view; ``mask`` (H, W) bool occluder pixels of A; ``n_refilled`` pixels coloured
    from B; ``n_unseen`` masked pixels B does not see (filled from their surroundings)."""

    image: np.ndarray
    mask: np.ndarray
    n_refilled: int
    n_unseen: int


def _sample(image: np.ndarray, x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Bilinear values (N, C) or (N,) float32 of ``image`` at pixel positions (x, y) (cv2.remap wants < 32767 rows)."""
    n = x.size
    width = 1024
    rows = -(-n // width)
    mx = np.zeros(rows * width, np.float32)
    my = np.zeros(rows * width, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(
        image,
        mx.reshape(rows, width),
        my.reshape(rows, width),
        cv2.INTER_LINEAR,
        borderMode=cv2.BORDER_REFLECT,
    )
    return out.reshape((-1,) + image.shape[2:])[:n].astype(np.float32)


@njit(cache=True, nogil=True)
def _bilinear2(img, x, y):
    h, w = img.shape
    x = min(max(x, 0.0), w - 1.0)
    y = min(max(y, 0.0), h - 1.0)
    x0 = int(np.floor(x))
    y0 = int(np.floor(y))
    x1 = min(x0 + 1, w - 1)
    y1 = min(y0 + 1, h - 1)
    fx = x - x0
    fy = y - y0
    top = img[y0, x0] * (1 - fx) + img[y0, x1] * fx
    bot = img[y1, x0] * (1 - fx) + img[y1, x1] * fx
    return top * (1 - fy) + bot * fy


@njit(cache=True, nogil=True)
def _refill_from_b(
    rows,
    cols,
    h,
    w,
    grid,
    depth_a,
    rot,
    trans,
    kb,
    dist,
    has_dist,
    wbc,
    hbc,
    depth_b,
    mask_b,
    vis_rel,
    seen,
    uv,
    i_lo,
    i_hi,
):
    """Per A pixel (items i_lo..i_hi of rows/cols): lift through A's depth behind the occluder, move into B,
    project (OpenCV pinhole distortion), keep it where B sees that surface (B's depth not nearer, not B's occluder):
    ``seen[i]`` and where in B (``uv[i]``, pixels). Depends on the geometry only, not on the frames."""
    dh, dw = depth_a.shape
    hb, wb = depth_b.shape
    sxa, sya = dw / w, dh / h
    sxb, syb = wb / wbc, hb / hbc
    for i in range(i_lo, i_hi):
        r = rows[i]
        c = cols[i]
        z = _bilinear2(depth_a, (c + 0.5) * sxa - 0.5, (r + 0.5) * sya - 0.5)
        if not (z > 0):
            continue
        xa = grid[r, c, 0] * z
        ya = grid[r, c, 1] * z
        px = rot[0, 0] * xa + rot[0, 1] * ya + rot[0, 2] * z + trans[0]
        py = rot[1, 0] * xa + rot[1, 1] * ya + rot[1, 2] * z + trans[1]
        pz = rot[2, 0] * xa + rot[2, 1] * ya + rot[2, 2] * z + trans[2]
        if pz <= 0.05:
            continue
        x = px / pz
        y = py / pz
        u, v = pixel_from_normalised(x, y, kb, dist, has_dist)
        if not (u >= -0.5 and u < wbc - 0.5 and v >= -0.5 and v < hbc - 0.5):
            continue
        ub = min(max(int(np.rint((u + 0.5) * sxb - 0.5)), 0), wb - 1)
        vb = min(max(int(np.rint((v + 0.5) * syb - 0.5)), 0), hb - 1)
        if depth_b[vb, ub] < pz * (1 - vis_rel) or mask_b[vb, ub]:
            continue
        seen[i] = True
        uv[i, 0] = u
        uv[i, 1] = v


@njit(cache=True, nogil=True)
def _sample_b(image_b, seen, uv, colours, i_lo, i_hi):
    """B's colour at ``uv`` of the seen items i_lo..i_hi, bilinear (the weights once for the three channels)."""
    hi, wi = image_b.shape[0], image_b.shape[1]
    for i in range(i_lo, i_hi):
        if not seen[i]:
            continue
        xb = min(max(uv[i, 0], 0.0), wi - 1.0)
        yb = min(max(uv[i, 1], 0.0), hi - 1.0)
        x0 = int(xb)
        y0 = int(yb)
        x1 = min(x0 + 1, wi - 1)
        y1 = min(y0 + 1, hi - 1)
        fx = xb - x0
        fy = yb - y0
        w00 = (1 - fx) * (1 - fy)
        w01 = fx * (1 - fy)
        w10 = (1 - fx) * fy
        w11 = fx * fy
        for k in range(3):
            colours[i, k] = (
                image_b[y0, x0, k] * w00
                + image_b[y0, x1, k] * w01
                + image_b[y1, x0, k] * w10
                + image_b[y1, x1, k] * w11
            )


@njit(cache=True, nogil=True)
def _patch_for_fill(patch, known, rr, cc, seen, colours, i_lo, i_hi):
    """Write B's refill into the fill patch and mark those pixels known (in place), items i_lo..i_hi."""
    for i in range(i_lo, i_hi):
        if seen[i]:
            for k in range(3):
                patch[rr[i], cc[i], k] = np.uint8(min(255.0, max(0.0, colours[i, k] + 0.5)))
            known[rr[i], cc[i]] = True


@njit(cache=True, nogil=True)
def _composite(result, r0, c0, rr, cc, in_mask, seen, colours, filled, has_filled, dist, ramp, i_lo, i_hi):
    """Blend the refill into ``result`` (in place) at items i_lo..i_hi of the mask and its seam ring."""
    for i in range(i_lo, i_hi):
        if in_mask[i]:
            a = 1.0
        elif seen[i]:
            a = 1.0 - dist[rr[i], cc[i]] / ramp
            if a <= 0.0:
                continue
        else:
            continue
        r = r0 + rr[i]
        c = c0 + cc[i]
        for k in range(3):
            if seen[i]:
                v = colours[i, k]
            elif has_filled:
                v = np.float32(filled[rr[i], cc[i], k])
            else:
                v = np.float32(result[r, c, k])
            x = a * v + (1.0 - a) * result[r, c, k] + 0.5
            result[r, c, k] = np.uint8(min(255.0, max(0.0, x)))


def remove_occluder(
    image_a: np.ndarray,
    camera_a: CameraModel,
    depth_behind_a: np.ndarray,
    mask_a: np.ndarray,
    image_b: np.ndarray | None,
    camera_b: CameraModel | None,
    depth_b: np.ndarray | None,
    mask_b: np.ndarray | None = None,
    config: OccluderConfig = OccluderConfig(),
    cache: dict | None = None,
) -> OccluderResult:
    """Refill the occluder pixels ``mask_a`` of ``image_a`` from camera B.

    ``depth_behind_a``: A's dense depth without the occluder (metres, any resolution); ``depth_b``: B's dense depth
    with it (any resolution); ``mask_b``: B's occluder pixels (at ``depth_b``'s resolution). Without B (``None``)
    every masked pixel is filled from its surroundings. Never raises on missing data: it counts.

    ``cache``: a dict kept by the caller between frames. While ``mask_a``, both depths and ``mask_b`` are the same
    objects (so never edit them in place) and the cameras and config are unchanged, which pixel of B each masked
    pixel shows is kept and only B's colours are sampled again; the result is the one a full refill gives.
    """
    h, w = image_a.shape[:2]
    g = _mask_geometry(mask_a, h, w, max(0, int(config.feather_px)))
    mask, fp = g["mask"], g["feather_px"]
    if g["n_mask"] == 0:
        return OccluderResult(np.asarray(image_a).copy(), mask, 0, 0)
    rows, cols, in_mask = g["rows"], g["cols"], g["in_mask"]
    seen = np.zeros(rows.size, np.bool_)
    colours = np.zeros((rows.size, 3), np.float32)
    if image_b is not None and camera_b is not None and depth_b is not None and camera_b.model == "pinhole":
        hb, wb = depth_b.shape
        mb = np.zeros((hb, wb), np.bool_) if mask_b is None else np.asarray(mask_b, bool)
        if mb.shape != (hb, wb):
            mb = cv2.resize(mb.astype(np.uint8), (wb, hb), interpolation=cv2.INTER_NEAREST).astype(bool)
        key = (
            id(mask_a),
            id(depth_behind_a),
            id(depth_b),
            id(mask_b),
            camera_a.K.tobytes(),
            camera_a.camera_from_world.tobytes(),
            camera_b.K.tobytes(),
            camera_b.camera_from_world.tobytes(),
            camera_b.dist.tobytes(),
            (h, w),
            config,
        )
        kept = cache.get("refill") if cache is not None else None
        # the objects of the key are held by the kept entry, so their ids cannot be reused while it lives
        if kept is not None and kept["key"] == key:
            seen, uv = kept["seen"], kept["uv"]
        else:
            uv = np.zeros((rows.size, 2), np.float64)
            b_from_a = camera_b.camera_from_world @ camera_a.world_from_camera
            d12 = np.zeros(12)
            d12[: camera_b.dist.size] = camera_b.dist
            run_in_bands(
                _refill_from_b,
                rows.size,
                config.threads,
                rows.size,
                20_000,
                rows,
                cols,
                h,
                w,
                normalised_grid(camera_a, h, w),
                np.ascontiguousarray(depth_behind_a, dtype=np.float32),
                np.ascontiguousarray(b_from_a[:3, :3]),
                np.ascontiguousarray(b_from_a[:3, 3]),
                camera_b.K,
                d12,
                camera_b.has_distortion,
                camera_b.width,
                camera_b.height,
                np.ascontiguousarray(depth_b, dtype=np.float32),
                np.ascontiguousarray(mb),
                float(config.visibility_rel),
                seen,
                uv,
            )
            if cache is not None:
                held = (mask_a, depth_behind_a, depth_b, mask_b)
                cache["refill"] = {"key": key, "held": held, "seen": seen, "uv": uv}
        run_in_bands(
            _sample_b,
            rows.size,
            config.threads,
            rows.size,
            50_000,
            np.ascontiguousarray(image_b),
            seen,
            uv,
            colours,
        )
    r0, r1, c0, c1 = g["bbox"]
    full = np.asarray(image_a)
    result = full.copy()
    rr, cc = g["rr"], g["cc"]
    n_seen_in_mask = int(np.count_nonzero(seen & in_mask))
    n_unseen = g["n_mask"] - n_seen_in_mask
    filled = np.zeros((1, 1, 3), np.uint8)
    if n_unseen:
        # what B does not see: push-pull from the surroundings (A outside the mask, B's refill inside)
        patch = full[r0:r1, c0:c1].copy()
        known = g["outside"].copy()
        run_in_bands(
            _patch_for_fill, rr.size, config.threads, rr.size, 50_000, patch, known, rr, cc, seen, colours
        )
        ph, pw = known.shape
        if ph * pw > 150_000:
            # a large region: fill at half resolution (the fill is smooth anyway), keep only fully known cells
            hs, ws = (ph + 1) // 2, (pw + 1) // 2
            small = cv2.resize(patch, (ws, hs), interpolation=cv2.INTER_AREA)
            known_s = cv2.resize(known.astype(np.float32), (ws, hs), interpolation=cv2.INTER_AREA) > 0.99
            filled = cv2.resize(fill_holes(small, known_s), (pw, ph), interpolation=cv2.INTER_LINEAR)
        else:
            filled = fill_holes(patch, known)
    # the refill's weight is 1 on the mask and falls to 0 over feather_px outside it, so no pixel of the
    # occluder's own edge in A survives; seam pixels B does not see keep A
    run_in_bands(
        _composite,
        rr.size,
        config.threads,
        rr.size,
        50_000,
        result,
        r0,
        c0,
        rr,
        cc,
        in_mask,
        seen,
        colours,
        filled,
        n_unseen > 0,
        g["dist"],
        float(fp + 1),
    )
    return OccluderResult(result, mask, n_seen_in_mask, n_unseen)


_GEOMETRY: dict[tuple, tuple[np.ndarray, np.ndarray, dict]] = {}


@njit(cache=True, nogil=True)
def _pixels_of(work, mask, y0, x0):
    """The set pixels of ``work`` (a window of the image at row y0, column x0) in row-major order, as np.nonzero
    gives them: (rows, cols) int64 in the image, whether each is in ``mask`` (the full image), and their bounding
    rows and columns (first, last)."""
    hw, ww = work.shape
    n = 0
    for r in range(hw):
        for c in range(ww):
            if work[r, c]:
                n += 1
    rows = np.empty(n, np.int64)
    cols = np.empty(n, np.int64)
    inside = np.empty(n, np.bool_)
    cmin, cmax = ww, -1
    i = 0
    for r in range(hw):
        for c in range(ww):
            if work[r, c]:
                rows[i] = r + y0
                cols[i] = c + x0
                inside[i] = mask[r + y0, c + x0]
                cmin = min(cmin, c)
                cmax = max(cmax, c)
                i += 1
    return rows, cols, inside, (rows[0], rows[n - 1], cmin + x0, cmax + x0)


def _mask_geometry(mask_a: np.ndarray, h: int, w: int, fp: int) -> dict:
    """What :func:`remove_occluder` derives from the mask alone (it changes once per scan, not per frame):
    the full-size mask, the pixels of the mask and its seam ring, their bounding box and the seam distance.
    Cached per mask object and checked against a copy of its contents, so a mask edited in place is recomputed;
    a read-only mask (the view pipeline's, kept for a scan) cannot be edited, so its identity is enough."""
    key = (id(mask_a), h, w, fp)
    hit = _GEOMETRY.get(key)
    if (
        hit is not None
        and hit[0] is mask_a
        and (
            (isinstance(mask_a, np.ndarray) and not mask_a.flags.writeable and mask_a.base is None)
            or np.array_equal(hit[1], mask_a)
        )
    ):
        return hit[2]
    mask = np.asarray(mask_a, bool)
    if mask.shape != (h, w):
        mask = cv2.resize(mask.astype(np.uint8), (w, h), interpolation=cv2.INTER_NEAREST).astype(bool)
    g: dict = {"mask": mask, "feather_px": fp, "n_mask": int(np.count_nonzero(mask))}
    if g["n_mask"]:
        # the refill covers the mask and a seam ring outside it, where it is blended into A; everything below
        # happens inside the mask's bounding box grown by the seam (the same pixels, in the same order)
        bx, by, bw, bh = cv2.boundingRect(np.ascontiguousarray(mask).view(np.uint8))
        y0, y1 = max(0, by - fp), min(h, by + bh + fp)
        x0, x1 = max(0, bx - fp), min(w, bx + bw + fp)
        work = np.ascontiguousarray(mask[y0:y1, x0:x1])
        if fp:
            work = cv2.dilate(
                work.view(np.uint8), cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * fp + 1,) * 2)
            ).view(bool)
        rows, cols, in_mask, (wr0, wr1, wc0, wc1) = _pixels_of(work, np.ascontiguousarray(mask), y0, x0)
        pad = 2
        r0, r1 = max(0, wr0 - pad), min(h, wr1 + pad + 1)
        c0, c1 = max(0, wc0 - pad), min(w, wc1 + pad + 1)
        sub = mask[r0:r1, c0:c1]
        g.update(
            rows=rows,
            cols=cols,
            in_mask=in_mask,
            bbox=(r0, r1, c0, c1),
            rr=rows - r0,
            cc=cols - c0,
            outside=np.ascontiguousarray(~sub),
            dist=(
                cv2.distanceTransform((~sub).view(np.uint8), cv2.DIST_L2, 3)
                if fp
                else np.zeros(sub.shape, np.float32)
            ),
        )
    if len(_GEOMETRY) > 8:
        _GEOMETRY.clear()
    _GEOMETRY[key] = (mask_a, np.array(mask_a, copy=True), g)
    return g
