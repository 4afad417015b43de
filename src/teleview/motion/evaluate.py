"""How far lidar odometry drifts from a reference trajectory, and the KITTI sequence it is measured on.

Translation drift is the end-point position error as a percentage of the distance travelled along the reference.
KITTI's reference poses are those of its left grey camera (z forward); the lidar's poses are the same motion seen
from the Velodyne, ``lidar_k = inv(X) @ camera_k @ X`` with ``X = camera_from_velodyne``. The lidar's position in
the camera's first frame, ``camera_k[:3, 3] + (camera_k[:3, :3] - I) @ X[:3, 3]``, needs only the lever arm
``X[:3, 3]`` (a lever-arm error of a few centimetres moves it by under a millimetre over a short drive); the
remaining unknown rotation between the two frames is fitted once over the whole trajectory (Kabsch, both starting
at the origin) when the sequence comes without its own calibration.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleview.sensors import Scan, SensorDataError
from teleview.sensors.kitti import read_velodyne_bin

from .odometry import LidarOdometry, OdometryConfig

__all__ = [
    "DriftReport",
    "translation_drift",
    "read_kitti_poses",
    "kitti_lidar_positions",
    "KITTI_CAMERA_FROM_VELODYNE_LEVER_M",
    "KITTI_VERTICAL_OFFSET_DEG",
    "kitti_vertical_correction",
    "OdometryRun",
    "run_kitti_odometry",
]

#: KITTI's odometry scans are tilted by this much in elevation (an intrinsic calibration error of its HDL-64E that
#: KISS-ICP's KITTI reader and IMLS-SLAM correct); :func:`kitti_vertical_correction` undoes it
KITTI_VERTICAL_OFFSET_DEG = 0.205

#: translation of KITTI's camera_from_velodyne (the 2011-09-26 calibration, calib_velo_to_cam.txt T)
KITTI_CAMERA_FROM_VELODYNE_LEVER_M = (-4.069766e-03, -7.631618e-02, -2.717806e-01)


@dataclass(frozen=True)
class DriftReport:
    """End-point translation error of an estimated trajectory against a reference."""

    distance_m: float
    end_error_m: float
    drift_pct: float
    #: estimated minus reference path length, as a percentage of the reference's (scale error)
    path_length_error_pct: float
    max_error_m: float
    rotation_fitted: bool
    frames: int


def _kabsch_rotation(src: np.ndarray, dst: np.ndarray) -> np.ndarray:
    h = src.T @ dst
    u, _, vt = np.linalg.svd(h)
    d = np.diag([1.0, 1.0, np.sign(np.linalg.det(vt.T @ u.T))])
    return vt.T @ d @ u.T


def translation_drift(
    estimated_m: np.ndarray, reference_m: np.ndarray, fit_rotation: bool = False
) -> DriftReport:
    """Drift of ``estimated_m`` (T, 3) positions against ``reference_m`` (T, 3), both starting at their first
    position; ``fit_rotation``: first rotate the estimate by the one rotation that best matches the reference."""
    est = np.asarray(estimated_m, dtype=np.float64)
    ref = np.asarray(reference_m, dtype=np.float64)
    if est.shape != ref.shape or est.ndim != 2 or est.shape[1] != 3 or est.shape[0] < 2:
        raise ValueError(
            f"translation_drift: need two (T, 3) arrays with T >= 2, got {est.shape}, {ref.shape}"
        )
    est = est - est[0]
    ref = ref - ref[0]
    if fit_rotation:
        est = est @ _kabsch_rotation(est, ref).T
    distance = float(np.linalg.norm(np.diff(ref, axis=0), axis=1).sum())
    est_len = float(np.linalg.norm(np.diff(est, axis=0), axis=1).sum())
    err = np.linalg.norm(est - ref, axis=1)
    return DriftReport(
        distance_m=distance,
        end_error_m=float(err[-1]),
        drift_pct=100.0 * float(err[-1]) / distance if distance > 0 else float("nan"),
        path_length_error_pct=100.0 * (est_len - distance) / distance if distance > 0 else float("nan"),
        max_error_m=float(err.max()),
        rotation_fitted=bool(fit_rotation),
        frames=int(est.shape[0]),
    )


def kitti_vertical_correction(
    points: np.ndarray, offset_deg: float = KITTI_VERTICAL_OFFSET_DEG
) -> np.ndarray:
    """Each point turned up by ``offset_deg`` about the horizontal axis across its own azimuth."""
    p = np.asarray(points, dtype=np.float64)
    axis = np.cross(p, [0.0, 0.0, 1.0])
    norm = np.linalg.norm(axis, axis=1, keepdims=True)
    axis = np.divide(axis, norm, out=np.zeros_like(axis), where=norm > 0)
    a = np.radians(offset_deg)
    along = np.sum(axis * p, axis=1, keepdims=True)
    return p * np.cos(a) + np.cross(axis, p) * np.sin(a) + axis * along * (1 - np.cos(a))


def read_kitti_poses(path: str | Path) -> np.ndarray:
    """KITTI odometry poses (T, 4, 4): a file of 12 numbers a line (row-major 3x4), or a folder of ``<k>.txt``
    files of one such line each, read in numeric order."""
    p = Path(path)
    if p.is_dir():
        files = sorted((f for f in p.glob("*.txt") if f.stem.isdigit()), key=lambda f: int(f.stem))
        if not files:
            raise SensorDataError(f"{p}: no <k>.txt pose files (expected KITTI 3x4 poses, 12 numbers a line)")
        rows = [_pose_lines(f) for f in files]
        return np.concatenate(rows)
    return _pose_lines(p)


def _pose_lines(p: Path) -> np.ndarray:
    try:
        text = p.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as exc:
        raise SensorDataError(f"{p}: cannot read KITTI poses ({exc})") from None
    out = []
    for lineno, line in enumerate(text.splitlines(), 1):
        if not line.strip():
            continue
        try:
            vals = [float(v) for v in line.split()]
        except ValueError:
            raise SensorDataError(f"{p}: line {lineno}: expected 12 numbers (a 3x4 pose)") from None
        if len(vals) != 12 or not np.all(np.isfinite(vals)):
            raise SensorDataError(
                f"{p}: line {lineno}: expected 12 finite numbers (a 3x4 pose), got {len(vals)}"
            )
        t = np.eye(4)
        t[:3] = np.reshape(vals, (3, 4))
        out.append(t)
    if not out:
        raise SensorDataError(f"{p}: no poses in the file")
    return np.stack(out)


def kitti_lidar_positions(camera_poses: np.ndarray, lever_m=KITTI_CAMERA_FROM_VELODYNE_LEVER_M) -> np.ndarray:
    """(T, 3): the Velodyne's positions in the first camera frame's axes, from KITTI camera poses (T, 4, 4)."""
    cam = np.asarray(camera_poses, dtype=np.float64)
    lever = np.asarray(lever_m, dtype=np.float64)
    return cam[:, :3, 3] + np.einsum("nij,j->ni", cam[:, :3, :3] - np.eye(3), lever)


@dataclass(frozen=True)
class OdometryRun:
    """Lidar odometry over a KITTI sequence: drift and time per scan."""

    drift: DriftReport
    scan_ms: tuple[float, ...]
    #: process CPU time per scan (all threads), less sensitive to a shared machine's load than wall time
    scan_cpu_ms: tuple[float, ...]
    world_from_lidar: np.ndarray

    @property
    def median_scan_ms(self) -> float:
        return float(np.median(self.scan_ms))


def run_kitti_odometry(
    sequence_dir: str | Path, config: OdometryConfig | None = None, vertical_correction: bool = True
) -> OdometryRun:
    """Run :class:`LidarOdometry` over ``sequence_dir/velodyne/*.bin`` (10 Hz) and compare it with
    ``sequence_dir/poses`` (rotation between the frames fitted, see the module text). ``vertical_correction``:
    undo KITTI's elevation offset first (:func:`kitti_vertical_correction`)."""
    root = Path(sequence_dir)
    files = sorted((root / "velodyne").glob("*.bin"))
    if len(files) < 2:
        raise SensorDataError(f"{root / 'velodyne'}: need at least two KITTI .bin scans")
    truth = read_kitti_poses(root / "poses")
    if len(truth) != len(files):
        raise SensorDataError(f"{root}: {len(files)} scans but {len(truth)} poses")
    odo = LidarOdometry(config=config)
    ms, cpu_ms, poses = [], [], []
    for k, f in enumerate(files):
        pts, refl = read_velodyne_bin(f)
        if vertical_correction:
            pts = kitti_vertical_correction(pts)
        scan = Scan(pts, "velodyne", k * 100_000_000, k, intensity=refl)
        c0, t0 = time.process_time(), time.perf_counter()
        poses.append(odo.register(scan))
        ms.append((time.perf_counter() - t0) * 1e3)
        cpu_ms.append((time.process_time() - c0) * 1e3)
    est = np.stack(poses)
    drift = translation_drift(est[:, :3, 3], kitti_lidar_positions(truth), fit_rotation=True)
    return OdometryRun(drift, tuple(ms), tuple(cpu_ms), est)
