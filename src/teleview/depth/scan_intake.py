"""A new scan's way in to the views: the rig's ego-motion is told of it, and the per-ray temporal filter, which
assumes a standing rig, cleans it, or lets it pass as it is while the machine moves."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleview.sensors import Scan

from .stages import StageRunner
from .temporal_filter import TemporalFilter

__all__ = ["ScanIntake", "take_scan", "STANDING_M_S", "STANDING_DEG_S"]

#: a machine slower than this (m/s, and deg/s of turn) counts as standing: the temporal filter runs
STANDING_M_S, STANDING_DEG_S = 0.05, 0.5


@dataclass(frozen=True, eq=False)
class ScanIntake:
    """What :func:`take_scan` made of a scan: the scan the views use (filtered, or as it came), the filter's
    counts (None: the last ones still stand), and the rig's trajectory to move its points with (None: standing,
    or no motion known)."""

    scan: Scan
    counts: dict[str, int] | None
    trajectory: object | None


def _take(ego, scan: Scan):
    """(the ego-motion's pose at the scan, its trajectory), after it took the scan."""
    return ego.add_scan(scan), ego.trajectory


def _moving(scan: Scan, ego, runner: StageRunner, flags: list[str]):
    """(whether the machine moves at the scan's time, the trajectory or None), after the ego-motion took it."""
    pose, traj = runner.one("motion", flags, _take, ego, scan) or (None, None)
    if pose is None or traj is None or len(traj) < 2:
        flags.append(f"ego_motion_unknown: {ego.source} gives no motion at scan {scan.seq}")
        return False, None
    v, w = traj.velocity_at(scan.capture_ns)
    return bool(np.linalg.norm(v) > STANDING_M_S or np.degrees(np.linalg.norm(w)) > STANDING_DEG_S), traj


def take_scan(
    scan: Scan, temporal: TemporalFilter, ego, use_filter: bool, runner: StageRunner, flags: list[str]
) -> ScanIntake:
    """Take a new scan in: ``ego`` (an EgoMotion, or None for a standing rig) registers it; with ``use_filter``
    the temporal filter cleans it, unless the machine moves (the filter is then reset and the scan passes,
    ``counts["filter_bypassed_moving"]``). A failing filter passes the scan as it is (flagged)."""
    moving, traj = (False, None) if ego is None else _moving(scan, ego, runner, flags)
    if use_filter and moving:
        temporal.reset()
        return ScanIntake(scan, {"filter_bypassed_moving": 1}, traj)
    if not use_filter:
        return ScanIntake(scan, {}, traj)
    fs = runner.one("filter", flags, temporal.update, scan)
    if fs is None:
        return ScanIntake(scan, None, traj)
    counts = {
        "scan_invalid": fs.n_invalid,
        "scan_unindexed": fs.n_unindexed,
        "filter_resets": fs.n_reset,
        "filter_filled": fs.n_filled,
    }
    return ScanIntake(fs.scan, counts, traj)
