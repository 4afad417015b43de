"""What the view pipeline takes and gives: its configuration, its stages, one frame's result and its flags."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teleview.depth import CompletionConfig, PierceConfig, TemporalFilterConfig
from teleview.depth.occluders import OccluderConfig
from teleview.depth.scan_products import ScanContext
from teleview.rig import Rig
from teleview.sensors import Frame

from .novel import RenderConfig

__all__ = ["STAGES", "Flag", "PipelineConfig", "ViewResult", "frame_images", "scan_context"]

STAGES = ("filter", "project", "pierce", "ground", "complete", "occluder", "novel")


@dataclass(frozen=True)
class PipelineConfig:
    """What the pipeline does and at which resolution.

    ``augmented_camera``/``helper_camera``: camera A (its occluder removed) and camera B (refills it); ``None``
    picks the rig's first and second camera. ``depth_scale``: depth images are computed at this fraction of each
    camera's resolution. ``novel_scale``: novel views at this fraction of camera A's resolution.
    ``max_scan_age_ms``: a scan older than this (against the newest frame) is still used but flagged stale.
    ``threads``: the cameras' completions and the novel views each run in this many threads (1 = one after
    another, each completion then splitting its large levels over ``completion_config.threads``). The output does
    not depend on it.
    ``depth_per_frame``: False (default): each camera's depth is completed once per scan, guided by the camera's
    frame that the scan arrived with, and kept until the next scan (the sparse depth changes only with the scan,
    and the guide image closest to the scan's time is the one whose edges agree with its points); True: completed
    again for every frame, guided by that frame.
    ``backend``: ``"cpu"`` (numba/OpenCV), ``"gpu"`` (completion and novel views through CuPy,
    :mod:`teleview.depth.gpu` and :mod:`teleview.views.gpu`; refused when CuPy or a CUDA device is missing) or
    ``"auto"`` (the GPU when one is present, else the CPU).
    """

    augmented_camera: str | None = None
    helper_camera: str | None = None
    lidar: str | None = None
    depth_scale: float = 0.5
    novel_scale: float = 0.5
    completion: str = "guided"
    filter: TemporalFilterConfig = field(default_factory=TemporalFilterConfig)
    pierce: PierceConfig | None = None
    completion_config: CompletionConfig = field(default_factory=CompletionConfig)
    occluder: OccluderConfig | None = None
    render: RenderConfig = field(default_factory=RenderConfig)
    max_scan_age_ms: float = 250.0
    threads: int = 2
    depth_per_frame: bool = False
    backend: str = "auto"


class Flag(str):
    """One thing that went wrong or was missing in a frame: its text (``"stale_scan: 310 ms old"``) with its
    ``kind``, the fixed word before the colon (``"stale_scan"``), for counting and tests."""

    __slots__ = ()

    @property
    def kind(self) -> str:
        return self.split(":", 1)[0]


@dataclass(frozen=True, eq=False)
class ViewResult:
    """One frame's output.

    ``augmented`` (H, W, 3) uint8 camera A with the occluder removed (camera A's frame as is when that stage is
    off; ``None`` without a frame of A); ``novel`` name -> (h, w, 3) uint8; ``depths`` camera -> dense (h, w)
    float32 metres at ``depth_scale``; ``occluder_mask`` camera A's occluder pixels; ``stage_ms`` per stage and
    ``total``; ``counts`` (points, filled drop-outs, pierce-through removed, refilled pixels, ...); ``flags``
    what went wrong or was missing (:class:`Flag`; empty when all is well); ``scan_seq`` the scan used.
    """

    augmented: np.ndarray | None
    novel: dict[str, np.ndarray]
    depths: dict[str, np.ndarray]
    occluder_mask: np.ndarray | None
    stage_ms: dict[str, float]
    counts: dict[str, int]
    flags: list[str]
    scan_seq: int | None
    frame_ns: int | None


def frame_images(rig: Rig, frames, flags: list[str]) -> tuple[dict[str, np.ndarray], dict[str, int]]:
    """The images of ``rig``'s cameras in ``frames`` (Frame or array per camera name) that have the right shape,
    and their capture times (ns); each one left out is flagged (``missing_frame``, ``other_rig_frame``,
    ``bad_frame``)."""
    images: dict[str, np.ndarray] = {}
    frame_times: dict[str, int] = {}
    for name, spec in rig.cameras.items():
        fr = frames.get(name) if frames is not None else None
        if fr is None:
            flags.append(f"missing_frame: {name}")
            continue
        if isinstance(fr, Frame) and fr.rig is not None and fr.rig is not rig:
            flags.append(f"other_rig_frame: {name} was captured with rig {fr.rig.name!r}, not {rig.name!r}")
            continue
        img = fr.image if isinstance(fr, Frame) else np.asarray(fr)
        if img.shape != (spec.model.height, spec.model.width, 3) or img.dtype != np.uint8:
            flags.append(
                f"bad_frame: {name} is {img.shape} {img.dtype}, expected "
                f"({spec.model.height}, {spec.model.width}, 3) uint8"
            )
            continue
        images[name] = img
        if isinstance(fr, Frame):
            frame_times[name] = fr.capture_ns
    return images, frame_times


def scan_context(rig: Rig, config: PipelineConfig, backend: str) -> tuple[ScanContext, str | None]:
    """(the per-scan work's context for ``rig`` under ``config``, camera B or None): camera A and B are the
    configured ones, else the rig's first and second camera; the lidar the configured one, else the first.
    Raises ValueError for a rig without a camera or a lidar, KeyError for a camera or lidar it does not have."""
    if not rig.cameras:
        raise ValueError(f"ViewPipeline: rig {rig.name!r} has no camera")
    if not rig.lidars:
        raise ValueError(f"ViewPipeline: rig {rig.name!r} has no lidar")
    names = list(rig.cameras)
    camera_a = config.augmented_camera or names[0]
    camera_b = config.helper_camera or (names[1] if len(names) > 1 else None)
    for n in (camera_a, camera_b):
        if n is not None:
            rig.camera(n)  # raises KeyError naming the rig's cameras
    lidar = rig.lidar(config.lidar or next(iter(rig.lidars)))
    ctx = ScanContext.for_rig(
        rig,
        camera_a,
        lidar,
        config.depth_scale,
        config.pierce,
        config.occluder,
        config.completion,
        config.completion_config,
        backend,
    )
    return ctx, camera_b
