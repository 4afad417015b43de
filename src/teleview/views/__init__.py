"""View generation: occluder removal (diminished reality), novel views, and the per-frame ViewPipeline.

See docs/views.md.
"""

from .novel import RenderConfig, RenderResult, fill_holes, render
from .occluder import (
    OccluderConfig,
    OccluderResult,
    box_silhouette,
    occluder_mask,
    points_in_occluders,
    remove_occluder,
)
from .pipeline import (
    STAGES,
    Flag,
    PipelineConfig,
    ViewPipeline,
    ViewResult,
    default_novel_cameras,
    tune_allocator,
)
from .report import StageReport

__all__ = [
    "RenderConfig",
    "RenderResult",
    "fill_holes",
    "render",
    "OccluderConfig",
    "OccluderResult",
    "box_silhouette",
    "occluder_mask",
    "points_in_occluders",
    "remove_occluder",
    "STAGES",
    "StageReport",
    "Flag",
    "PipelineConfig",
    "ViewPipeline",
    "ViewResult",
    "default_novel_cameras",
    "tune_allocator",
]
