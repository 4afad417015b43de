"""From capture-time logs to a report: each sensor pair's sync-error distribution and what it costs.

For two cameras of the rig the cost is the mean depth uncertainty (eq. 5.2, sampled with a 95 % interval) at
the pair's mean and 95th-percentile |Δt|; for a pair with a lidar or an IMU it is how far an object at the
given speed moves in that time (a lidar point projected into the image is off by that much).

KITTI geometry: the ``--rig`` given, else a KITTI raw calibration (``calib_cam_to_cam.txt``) in the drive
folder's parent (KITTI's own layout), else KITTI's published stereo geometry (:func:`kitti_published_rig`).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from teleview.geometry import CameraModel, as_transform
from teleview.motion.odometry import ODOMETRY_DRIFT
from teleview.rig import CameraSpec, Rig

from .pair import sample_depth_uncertainty
from .timestamps import (
    TimestampError,
    pair_sync_errors,
    read_kitti_timestamp_folder,
    read_mcap_capture_times,
)

__all__ = ["KITTI_SENSOR", "DEFAULT_KITTI_STREAMS", "kitti_published_rig", "analyse_logs"]

#: KITTI raw stream names to the sensor names of teleview's KITTI rigs (teleview.rig.kitti)
KITTI_SENSOR = {
    "image_00": "cam0",
    "image_01": "cam1",
    "image_02": "cam2",
    "image_03": "cam3",
    "velodyne_points": "velodyne",
}
DEFAULT_KITTI_STREAMS = ["image_00", "image_01", "image_02", "image_03", "velodyne_points", "oxts"]


def kitti_published_rig() -> Rig:
    """KITTI's rectified cameras from the published setup (Geiger et al. 2013): 1242x375, f = 721.5 px,
    cam0/cam1 (grey) and cam2/cam3 (colour) 0.54 m apart, cam2 0.06 m left of cam0. Rig frame = cam0's frame."""
    k = np.array([[721.5377, 0, 609.5593], [0, 721.5377, 172.854], [0, 0, 1]])
    x = {"cam0": 0.0, "cam1": 0.54, "cam2": -0.06, "cam3": 0.48}
    cams = {
        n: CameraSpec(
            CameraModel(n, 1242, 375, k, world_from_camera=as_transform(None, [xi, 0, 0])), rate_hz=10.0
        )
        for n, xi in x.items()
    }
    return Rig(name="kitti-published-stereo", cameras=cams)


def _kitti_rig(folder: Path, rig_path: Path | None) -> tuple[Rig, str]:
    from teleview.rig.load import load_rig, rig_format

    if rig_path is not None:
        p = Path(rig_path)
        rig = load_rig(p, rectified=True) if rig_format(p) == "kitti-raw" else load_rig(p)
        return rig, str(p)
    parent = folder.resolve().parent
    if (parent / "calib_cam_to_cam.txt").is_file():
        return load_rig(parent, rectified=True), str(parent)
    return kitti_published_rig(), "KITTI published stereo geometry (0.54 m baseline, f = 721.5 px)"


#: pixel pairs drawn at most for the Δd left after compensation (a few seconds; its interval is wider)
RESIDUAL_PROPOSALS = 10_000_000


def _ego_effect(kind: str, sync: dict, speed_m_s: float, motion_error: float, effect, residual=None) -> dict:
    """The effect (``effect(speed, |Δt| ms)``: metres) of the rig's own motion at the mean and p95 |Δt|, without and
    with ego-motion compensation (``residual``, default ``effect``, at ``motion_error`` times the speed)."""
    residual = effect if residual is None else residual
    out = {"kind": kind, "machine_speed_m_s": speed_m_s}
    for key, dt_ms in (("at_mean_abs", sync["mean_abs_ms"]), ("at_p95_abs", sync["p95_abs_ms"])):
        out[key] = {
            "sync_error_ms": dt_ms,
            "uncompensated_m": float(effect(speed_m_s, dt_ms)),
            "compensated_m": float(residual(speed_m_s * motion_error, dt_ms)) if motion_error > 0 else 0.0,
        }
    return out


def analyse_logs(
    path: str | Path,
    *,
    speed_m_s: float,
    rig_path: str | Path | None = None,
    streams: list[str] | None = None,
    depth_range_m: tuple[float, float] | None = (0.5, 80.0),
    rel_half_width: float = 0.05,
    scale: float = 1.0,
    seed: int = 0,
    machine_speed_m_s: float = 0.0,
    motion_error: float = ODOMETRY_DRIFT,
) -> dict:
    """Report (a JSON-ready dict) for a KITTI raw drive folder or a teleview MCAP recording.

    ``scale`` evaluates Δd with each camera's image scaled by that factor (1: the rig's own pixels); Δd is a mean
    over pixel pairs and changes with the resolution, so the report names the pixels used (``resolution_px``).

    ``machine_speed_m_s`` > 0: the rig itself moves, so every static point moves relative to it at that speed. Each
    pair then also gets ``ego_motion``: its effect at that speed as measured (no compensation), and what is left
    once the pipeline moves the points by the ego-motion (the machine's velocity known to ``motion_error``, a
    fraction of it: the effect at ``motion_error`` times the speed). Objects moving on their own (``speed_m_s``)
    are not compensated."""
    p = Path(path)
    if not p.exists():
        raise FileNotFoundError(f"{p}: no such timestamp folder or MCAP file")
    if p.is_dir():
        times = read_kitti_timestamp_folder(p, streams or None)
        if streams is None:
            times = {k: v for k, v in times.items() if k in DEFAULT_KITTI_STREAMS}
        rig, geometry = _kitti_rig(p, Path(rig_path) if rig_path else None)
        sensor = {k: KITTI_SENSOR.get(k, k) for k in times}
        pairs = pair_sync_errors(times, match="index")
        source = "kitti-raw"
    else:
        times, rig_in_file = read_mcap_capture_times(p)
        if streams:
            missing = [s for s in streams if s not in times]
            if missing:
                raise TimestampError(f"{p}: no stream(s) {missing}; the recording has {sorted(times)}")
            times = {k: times[k] for k in streams}
        if rig_path is not None:
            from teleview.rig import load_rig

            rig, geometry = load_rig(rig_path), str(rig_path)
        else:
            rig, geometry = rig_in_file, f"rig in {p.name}"
        sensor = {k: k for k in times}
        pairs = pair_sync_errors(times, match="nearest")
        source = "mcap"
    rows = []
    for pe in pairs:
        s = pe.summary()
        a, b = sensor[pe.first], sensor[pe.second]
        row = {"sync": s, "sensors": [a, b]}
        if a in rig.cameras and b in rig.cameras and pe.frames:
            ca, cb = rig.camera(a), rig.camera(b)
            if scale != 1.0:
                ca, cb = ca.scaled(scale), cb.scaled(scale)
            eff = {"kind": "depth_uncertainty", "depth_range_m": depth_range_m, "resolution_scale": scale,
                   "resolution_px": [f"{c.width}x{c.height}" for c in (ca, cb)]}  # fmt: skip
            for key, dt_ms in (("at_mean_abs", s["mean_abs_ms"]), ("at_p95_abs", s["p95_abs_ms"])):
                r = sample_depth_uncertainty(
                    ca, cb, speed_m_s, dt_ms * 1e-3, depth_range_m=depth_range_m,
                    rel_half_width=rel_half_width, seed=seed,
                )  # fmt: skip
                eff[key] = {"sync_error_ms": dt_ms, "mean_m": r.mean_m, "ci95_m": [r.ci_low_m, r.ci_high_m],
                            "samples": len(r.samples)}  # fmt: skip
            row["effect"] = eff
            if machine_speed_m_s > 0:

                def dd(v, dt_ms, ca=ca, cb=cb, **kw):
                    return sample_depth_uncertainty(
                        ca, cb, v, dt_ms * 1e-3, depth_range_m=depth_range_m, rel_half_width=rel_half_width,
                        seed=seed, **kw,
                    ).mean_m  # fmt: skip

                # a residual motion is small, so few pixel pairs count: at most RESIDUAL_PROPOSALS drawn
                row["ego_motion"] = _ego_effect(
                    "depth_uncertainty", s, machine_speed_m_s, motion_error, dd,
                    lambda v, dt_ms, dd=dd: dd(v, dt_ms, max_proposals=RESIDUAL_PROPOSALS),
                )  # fmt: skip
        else:
            row["effect"] = {
                "kind": "displacement",
                "at_mean_abs_m": speed_m_s * s["mean_abs_ms"] * 1e-3 if pe.frames else math.nan,
                "at_p95_abs_m": speed_m_s * s["p95_abs_ms"] * 1e-3 if pe.frames else math.nan,
            }
            if machine_speed_m_s > 0 and pe.frames:
                row["ego_motion"] = _ego_effect(
                    "displacement", s, machine_speed_m_s, motion_error, lambda v, dt_ms: v * dt_ms * 1e-3
                )
        rows.append(row)
    return {
        "source": source,
        "path": str(p),
        "geometry": geometry,
        "speed_m_s": speed_m_s,
        "machine_speed_m_s": machine_speed_m_s,
        "motion_error": motion_error if machine_speed_m_s > 0 else None,
        "streams": {k: int(len(v)) for k, v in times.items()},
        "pairs": rows,
    }
