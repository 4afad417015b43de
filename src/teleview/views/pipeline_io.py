"""What the view pipeline takes and gives: its configuration, its stages, one frame's result and its flags."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from teleview.depth import CompletionConfig, PierceConfig, TemporalFilterConfig
from teleview.depth.occluders import OccluderConfig

from .novel import RenderConfig

__all__ = ["STAGES", "Flag", "PipelineConfig", "ViewResult"]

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
