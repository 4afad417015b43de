"""How far a moving machine's lidar points land from where the camera sees them, before and after compensation.

On the driving sim every lidar ray's true surface point is known: the exact range along the ray, cast from the
rig's pose at the ray's own time, placed in the drift frame. The camera sees that point at its projection from
the camera's pose at the frame's capture time: the true pixel. A scan drawn as if the rig stood still puts the
measured point at ``camera_from_lidar @ point`` (before); compensation first moves it with the ego-motion to the
frame's time (after). Depth edges are where the error shows: the near side of every range jump along a lidar
ring (a silhouette against what lies behind it); the figures are reported for those points and for all points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleview.geometry import invert, transform_points
from teleview.motion import Trajectory, points_at_time

__all__ = ["ReprojectionReport", "edge_points", "sim_reprojection"]


@dataclass(frozen=True)
class ReprojectionReport:
    """Pixel distances between drawn and true positions of lidar points in one camera frame (medians, px)."""

    edge_before_px: float
    edge_after_px: float
    all_before_px: float
    all_after_px: float
    edge_points: int
    points: int
    frame_minus_sweep_ms: tuple[float, float]


def edge_points(range_m: np.ndarray, beam: np.ndarray, column: np.ndarray, jump: float = 0.15) -> np.ndarray:
    """Boolean per point: a neighbour on the same ring (next or previous column) lies more than ``jump`` (a
    fraction, and at least 0.3 m) farther away, so this point is the near side of a depth edge."""
    r = np.asarray(range_m, dtype=np.float64)
    order = np.lexsort((column, beam))
    rs, bs, cs = r[order], beam[order], column[order]
    same = (bs[1:] == bs[:-1]) & (cs[1:] - cs[:-1] == 1)
    far = (rs[1:] > rs[:-1] * (1 + jump)) & (rs[1:] - rs[:-1] > 0.3)
    near = (rs[:-1] > rs[1:] * (1 + jump)) & (rs[:-1] - rs[1:] > 0.3)
    edge = np.zeros(len(r), bool)
    edge[:-1] |= same & far  # the next one is far behind: this one is an edge
    edge[1:] |= same & near  # the previous one is far behind
    out = np.zeros(len(r), bool)
    out[order] = edge
    return out


def sim_reprojection(
    drift, camera: str, scan_seq: int, frame_ns: int, trajectory: Trajectory
) -> ReprojectionReport:
    """Before/after reprojection of the noisy scan ``scan_seq`` drawn into ``camera`` at ``frame_ns`` on a
    :class:`~teleview.sim.MineDrift`, compensated with ``trajectory`` (the sim's poses or an estimate)."""
    lidar = drift.rig.lidar(drift.cfg.lidar.name)
    rig_from_lidar = lidar.rig_from_lidar
    cam = drift.rig.camera(camera)  # pose: rig_from_camera
    meas = drift.lidar_scan(scan_seq)
    truth = drift.lidar_truth(scan_seq)
    beams = drift.cfg.lidar.beams
    ids_t = truth.column.astype(np.int64) * beams + truth.beam
    ids_m = meas.column.astype(np.int64) * beams + meas.beam
    k = np.searchsorted(ids_t, ids_m)
    ok = (k < len(ids_t)) & (ids_t[np.minimum(k, len(ids_t) - 1)] == ids_m)
    k = k[ok]
    p_true = truth.points[k].astype(np.float64)
    p_meas = meas.points[ok].astype(np.float64)
    t_i = meas.time_ns[ok]
    world_from_lidar = drift.world_from_rig(t_i) @ rig_from_lidar
    x_world = np.einsum("nij,nj->ni", world_from_lidar[:, :3, :3], p_true) + world_from_lidar[:, :3, 3]
    camera_from_world = invert(drift.world_from_rig(int(frame_ns)) @ cam.world_from_camera)
    uv_true, z_true = cam.project_camera_points(transform_points(camera_from_world, x_world))
    camera_from_lidar = invert(cam.world_from_camera) @ rig_from_lidar
    uv_before, _ = cam.project_camera_points(transform_points(camera_from_lidar, p_meas))
    moved = points_at_time(p_meas, t_i, trajectory, rig_from_lidar, int(frame_ns))
    uv_after, _ = cam.project_camera_points(transform_points(camera_from_lidar, moved))
    seen = (z_true > 0.5) & cam.in_image(uv_true)
    edges = edge_points(np.linalg.norm(p_true, axis=1), truth.beam[k], truth.column[k]) & seen
    e_before = np.linalg.norm(uv_before - uv_true, axis=1)
    e_after = np.linalg.norm(uv_after - uv_true, axis=1)
    dt_ms = (int(frame_ns) - t_i[seen]) * 1e-6

    def med(e, m):
        return float(np.nanmedian(e[m])) if np.any(m) else float("nan")

    return ReprojectionReport(
        edge_before_px=med(e_before, edges),
        edge_after_px=med(e_after, edges),
        all_before_px=med(e_before, seen),
        all_after_px=med(e_after, seen),
        edge_points=int(edges.sum()),
        points=int(seen.sum()),
        frame_minus_sweep_ms=(float(dt_ms.min()), float(dt_ms.max())) if len(dt_ms) else (0.0, 0.0),
    )
