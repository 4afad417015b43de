"""Rigid transforms as 4x4 float64 matrices named ``target_from_source``.

Chains read right to left: ``camera_from_world @ world_from_lidar`` is ``camera_from_lidar``.
Rotation vectors follow OpenCV's Rodrigues convention (axis times angle in radians).
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "as_transform",
    "compose",
    "invert",
    "transform_points",
    "transform_directions",
    "rotation_from_rvec",
    "rvec_from_rotation",
    "rotation_x",
    "rotation_y",
    "rotation_z",
    "look_at",
    "is_rigid",
    "rotation_from_rpy_deg",
    "rpy_deg_from_rotation",
    "nearest_rotation",
    "rotation_error",
    "CAMERA_FROM_LIDAR_AXES",
]


def as_transform(rotation: np.ndarray | None = None, translation: np.ndarray | None = None) -> np.ndarray:
    """Build a 4x4 transform from a 3x3 rotation and a 3-vector translation (metres)."""
    t = np.eye(4)
    if rotation is not None:
        t[:3, :3] = np.asarray(rotation, dtype=np.float64).reshape(3, 3)
    if translation is not None:
        t[:3, 3] = np.asarray(translation, dtype=np.float64).reshape(3)
    return t


def compose(*transforms: np.ndarray) -> np.ndarray:
    """Product of transforms, left to right as written: ``compose(a_from_b, b_from_c)`` is ``a_from_c``."""
    out = np.eye(4)
    for t in transforms:
        out = out @ np.asarray(t, dtype=np.float64)
    return out


def invert(target_from_source: np.ndarray) -> np.ndarray:
    """Exact inverse of a rigid transform (``source_from_target``)."""
    t = np.asarray(target_from_source, dtype=np.float64)
    r = t[:3, :3]
    out = np.eye(4)
    out[:3, :3] = r.T
    out[:3, 3] = -r.T @ t[:3, 3]
    return out


def transform_points(target_from_source: np.ndarray, points_in_source: np.ndarray) -> np.ndarray:
    """Apply a transform to (..., 3) points; returns float64 points in the target frame."""
    t = np.asarray(target_from_source, dtype=np.float64)
    p = np.asarray(points_in_source, dtype=np.float64)
    return p @ t[:3, :3].T + t[:3, 3]


def transform_directions(target_from_source: np.ndarray, directions_in_source: np.ndarray) -> np.ndarray:
    """Rotate (..., 3) direction vectors (no translation)."""
    t = np.asarray(target_from_source, dtype=np.float64)
    return np.asarray(directions_in_source, dtype=np.float64) @ t[:3, :3].T


def rotation_from_rvec(rvec: np.ndarray) -> np.ndarray:
    """Rodrigues: rotation vector (radians, axis * angle) to 3x3 matrix, as ``cv2.Rodrigues``."""
    r = np.asarray(rvec, dtype=np.float64).reshape(3)
    theta = float(np.linalg.norm(r))
    if theta < 1e-12:
        k = np.array([[0, -r[2], r[1]], [r[2], 0, -r[0]], [-r[1], r[0], 0]])
        return np.eye(3) + k
    k = r / theta
    kx = np.array([[0, -k[2], k[1]], [k[2], 0, -k[0]], [-k[1], k[0], 0]])
    return np.eye(3) + np.sin(theta) * kx + (1 - np.cos(theta)) * (kx @ kx)


def rvec_from_rotation(rotation: np.ndarray) -> np.ndarray:
    """Inverse Rodrigues: 3x3 rotation to rotation vector (radians), angle in [0, pi]."""
    r = np.asarray(rotation, dtype=np.float64)
    cos_t = np.clip((np.trace(r) - 1) / 2, -1.0, 1.0)
    theta = float(np.arccos(cos_t))
    w = np.array([r[2, 1] - r[1, 2], r[0, 2] - r[2, 0], r[1, 0] - r[0, 1]])
    if theta < 1e-8:
        return w / 2
    if np.pi - theta < 1e-6:
        # near pi: axis from the symmetric part
        b = (r + np.eye(3)) / 2
        i = int(np.argmax(np.diag(b)))
        axis = b[:, i] / np.sqrt(b[i, i])
        if np.dot(axis, w) < 0:
            axis = -axis
        return axis * theta
    return w * theta / (2 * np.sin(theta))


def rotation_x(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[1, 0, 0], [0, c, -s], [0, s, c]], dtype=np.float64)


def rotation_y(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, 0, s], [0, 1, 0], [-s, 0, c]], dtype=np.float64)


def rotation_z(angle_rad: float) -> np.ndarray:
    c, s = np.cos(angle_rad), np.sin(angle_rad)
    return np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]], dtype=np.float64)


def look_at(eye_in_world: np.ndarray, target_in_world: np.ndarray, up_in_world=(0.0, 0.0, 1.0)) -> np.ndarray:
    """``world_from_camera`` for an OpenCV camera (x right, y down, z forward) at ``eye`` looking at ``target``."""
    eye = np.asarray(eye_in_world, dtype=np.float64)
    z = np.asarray(target_in_world, dtype=np.float64) - eye
    z /= np.linalg.norm(z)
    up = np.asarray(up_in_world, dtype=np.float64)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to the up vector")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return as_transform(np.stack([x, y, z], axis=1), eye)


def is_rigid(transform: np.ndarray, tol: float = 1e-6) -> bool:
    """True when ``transform`` is a 4x4 with an orthonormal, right-handed rotation and a [0 0 0 1] last row."""
    t = np.asarray(transform, dtype=np.float64)
    if t.shape != (4, 4) or not np.all(np.isfinite(t)):
        return False
    r = t[:3, :3]
    return (
        np.allclose(r @ r.T, np.eye(3), atol=tol)
        and abs(np.linalg.det(r) - 1) < tol
        and np.allclose(t[3], [0, 0, 0, 1], atol=tol)
    )


#: ``camera_from_lidar`` for a lidar and camera at the same place, both looking forward:
#: lidar x forward, y left, z up  ->  camera x right, y down, z forward.
CAMERA_FROM_LIDAR_AXES = as_transform(np.array([[0, -1, 0], [0, 0, -1], [1, 0, 0]], dtype=np.float64))


def rotation_from_rpy_deg(roll_deg: float, pitch_deg: float, yaw_deg: float) -> np.ndarray:
    """R = Rz(yaw) @ Ry(pitch) @ Rx(roll), angles in degrees (the aerospace z-y'-x'' convention)."""
    r, p, y = (math.radians(a) for a in (roll_deg, pitch_deg, yaw_deg))
    cr, sr, cp, sp, cy, sy = math.cos(r), math.sin(r), math.cos(p), math.sin(p), math.cos(y), math.sin(y)
    rx = np.array([[1, 0, 0], [0, cr, -sr], [0, sr, cr]])
    ry = np.array([[cp, 0, sp], [0, 1, 0], [-sp, 0, cp]])
    rz = np.array([[cy, -sy, 0], [sy, cy, 0], [0, 0, 1]])
    return rz @ ry @ rx


def rpy_deg_from_rotation(rotation: np.ndarray) -> tuple[float, float, float]:
    """Inverse of :func:`rotation_from_rpy_deg` (pitch in [-90, 90] degrees)."""
    r = np.asarray(rotation, dtype=np.float64)
    pitch = math.asin(max(-1.0, min(1.0, -r[2, 0])))
    roll = math.atan2(r[2, 1], r[2, 2])
    yaw = math.atan2(r[1, 0], r[0, 0])
    return math.degrees(roll), math.degrees(pitch), math.degrees(yaw)


def nearest_rotation(matrix: np.ndarray) -> np.ndarray:
    """The rotation nearest (Frobenius) to a 3x3 matrix, ``U @ V.T`` from its SVD (what ``cv2.Rodrigues`` does)."""
    u, _, vt = np.linalg.svd(np.asarray(matrix, dtype=np.float64))
    r = u @ vt
    if np.linalg.det(r) < 0:
        u[:, -1] *= -1
        r = u @ vt
    return r


def rotation_error(rotation: np.ndarray) -> str:
    """A short description of how far a 3x3 matrix is from a rotation (for error messages)."""
    r = np.asarray(rotation, dtype=np.float64)
    return f"max |R R^T - I| = {np.abs(r @ r.T - np.eye(3)).max():.3g}, det(R) = {np.linalg.det(r):.9g}"
