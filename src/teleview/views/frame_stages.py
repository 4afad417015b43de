"""The per-frame stages the view pipeline runs on a scan's products: camera A's occluder refilled from camera B
(the augmented view), and the novel views splatted from every camera. A stage that fails is counted in the runner
and flagged; its output is then camera A's frame as it is, or no view."""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np

from teleview.depth.scan_products import ScanContext, ScanProducts
from teleview.depth.stages import StageRunner
from teleview.geometry import CameraModel

from .gpu import render as gpu_render
from .novel import RenderConfig, render
from .occluder import remove_occluder

__all__ = ["augment_camera_a", "novel_views"]


def augment_camera_a(
    runner: StageRunner,
    flags: list[str],
    counts: dict[str, int],
    ctx: ScanContext,
    camera_b: str | None,
    images: Mapping[str, np.ndarray],
    depths: Mapping[str, np.ndarray],
    products: ScanProducts,
    cache: dict,
) -> tuple[np.ndarray | None, np.ndarray | None]:
    """(camera A's frame with its occluder refilled from B, A's occluder mask); A's frame as is (and no mask)
    when the scan puts no occluder in it. ``cache``: the refill's geometry, kept by the caller between frames
    (:func:`~teleview.views.occluder.remove_occluder`)."""
    rig, a, b = ctx.rig, ctx.camera_a, camera_b
    augmented, mask_a = images.get(a), products.mask_a
    if augmented is None or mask_a is None:
        return augmented, None
    if a in depths:
        have_b = b is not None and b in images and b in depths
        res = runner.one(
            "occluder",
            flags,
            remove_occluder,
            augmented,
            rig.camera(a),
            depths[a],
            mask_a,
            images[b] if have_b else None,
            rig.camera(b) if have_b else None,
            depths[b] if have_b else None,
            products.masks_small.get(b) if have_b else None,
            ctx.occluder,
            cache,
        )
        if res is not None:
            augmented = res.image
            counts["occluder_pixels"] = res.n_refilled + res.n_unseen
            counts["occluder_refilled"] = res.n_refilled
            counts["occluder_unseen"] = res.n_unseen
        if not have_b:
            flags.append("occluder_no_helper_camera")
    return augmented, mask_a


def novel_views(
    runner: StageRunner,
    flags: list[str],
    counts: dict[str, int],
    ctx: ScanContext,
    cameras: Mapping[str, CameraModel],
    config: RenderConfig,
    splats: dict[str, dict],
    images: Mapping[str, np.ndarray],
    smalls: Mapping[str, np.ndarray],
    depths: Mapping[str, np.ndarray],
    augmented: np.ndarray | None,
    mask_a: np.ndarray | None,
    products: ScanProducts,
) -> dict[str, np.ndarray]:
    """View name -> (h, w, 3) uint8 for each virtual camera in ``cameras`` (side by side in the runner's threads),
    splatted from each camera's frame at depth resolution (``smalls``, else resized; camera A's with its occluder
    refilled); the other cameras' occluder pixels are not splatted. ``splats``: view name -> its splat cache,
    kept by the caller (between scans only the colours change). ``counts["novel_<view>_holes"]``."""
    a = ctx.camera_a
    srcs = {n: smalls.get(n, im) for n, im in images.items()}
    if augmented is not None and mask_a is not None:
        srcs[a] = ctx.small(a, augmented)
    skip = {n: m for n, m in products.masks_small.items() if n != a}
    if ctx.backend == "gpu":
        jobs = {v: (gpu_render, (ctx.rig, srcs, depths, cam, config, skip)) for v, cam in cameras.items()}
    else:
        jobs = {
            v: (render, (ctx.rig, srcs, depths, cam, config, skip, splats.setdefault(v, {})))
            for v, cam in cameras.items()
        }
    novel = {}
    for v, rr in runner.many("novel", flags, jobs).items():
        novel[v] = rr.image
        counts[f"novel_{v}_holes"] = rr.n_holes
    return novel
