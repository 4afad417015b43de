"""Depth stages: per-ray lidar temporal filter, projection into cameras, pierce-through removal, the occluder's
points and pixels, depth completion.

Functions on arrays and small frozen dataclasses; the filter is an explicit stateful object. See docs/views.md.
"""

from .completion import METHODS, CompletionConfig, complete
from .ground import GroundPlane, fit_ground_plane, seed_ground
from .occluders import OccluderConfig, box_silhouette, lidar_points_in_rig, occluder_mask, points_in_occluders
from .pierce import PierceConfig, PierceResult, remove_behind_boxes, remove_pierce_through, window_for
from .projection import ProjectedScan, project_scan
from .rings import ACROSS_RINGS, ALONG_RING, EXTENDED, MEASURED, RingsConfig, complete_rings
from .temporal_filter import (
    FilteredScan,
    TemporalFilter,
    TemporalFilterConfig,
    oscillation_amplitude,
    range_image,
    ray_indices,
)

__all__ = [
    "METHODS",
    "CompletionConfig",
    "complete",
    "RingsConfig",
    "complete_rings",
    "MEASURED",
    "ALONG_RING",
    "ACROSS_RINGS",
    "EXTENDED",
    "GroundPlane",
    "fit_ground_plane",
    "seed_ground",
    "OccluderConfig",
    "box_silhouette",
    "lidar_points_in_rig",
    "occluder_mask",
    "points_in_occluders",
    "PierceConfig",
    "PierceResult",
    "remove_pierce_through",
    "remove_behind_boxes",
    "window_for",
    "ProjectedScan",
    "project_scan",
    "FilteredScan",
    "TemporalFilter",
    "TemporalFilterConfig",
    "oscillation_amplitude",
    "range_image",
    "ray_indices",
]
