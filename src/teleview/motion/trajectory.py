"""A trajectory: the rig's pose over time, ``world_from_rig`` at sampled times, interpolated as a screw motion.

Between two samples the rig is taken to move with a constant twist (constant velocity and turn rate in its own
frame): ``pose(t) = pose_k @ exp(s * log(inv(pose_k) @ pose_k+1))`` with ``s`` the fraction of the interval. A rig
driving at constant speed and turn rate is then reproduced exactly, whatever the sample spacing; past the last
sample (or before the first) the nearest interval's twist is continued.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from teleview.errors import UserError
from teleview.geometry import invert

__all__ = ["Trajectory", "TrajectoryError", "se3_exp", "se3_log"]


class TrajectoryError(UserError, ValueError):
    """Poses or times that cannot form a trajectory (the message says which sample and why)."""


def _hat(w: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) skew-symmetric matrices."""
    out = np.zeros(w.shape[:-1] + (3, 3))
    out[..., 0, 1], out[..., 0, 2] = -w[..., 2], w[..., 1]
    out[..., 1, 0], out[..., 1, 2] = w[..., 2], -w[..., 0]
    out[..., 2, 0], out[..., 2, 1] = -w[..., 1], w[..., 0]
    return out


def _coefficients(theta: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """a = sin(t)/t, b = (1 - cos t)/t^2, c = (t - sin t)/t^3, with Taylor series near 0."""
    t2 = theta * theta
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    a = np.where(small, 1 - t2 / 6, np.sin(ts) / ts)
    b = np.where(small, 0.5 - t2 / 24, (1 - np.cos(ts)) / (ts * ts))
    c = np.where(small, 1 / 6 - t2 / 120, (ts - np.sin(ts)) / (ts * ts * ts))
    return a, b, c


def se3_exp(xi: np.ndarray) -> np.ndarray:
    """Twists (..., 6) = (v metres, w radians as a rotation vector) to 4x4 transforms (..., 4, 4)."""
    xi = np.asarray(xi, dtype=np.float64)
    v, w = xi[..., :3], xi[..., 3:]
    theta = np.linalg.norm(w, axis=-1)
    a, b, c = _coefficients(theta)
    k = _hat(w)
    k2 = k @ k
    eye = np.eye(3)
    rot = eye + a[..., None, None] * k + b[..., None, None] * k2
    vmat = eye + b[..., None, None] * k + c[..., None, None] * k2
    out = np.zeros(xi.shape[:-1] + (4, 4))
    out[..., :3, :3] = rot
    out[..., :3, 3] = (vmat @ v[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def se3_log(transform: np.ndarray) -> np.ndarray:
    """4x4 rigid transforms (..., 4, 4) to twists (..., 6) = (v, w); the inverse of :func:`se3_exp` for
    rotations below pi."""
    t = np.asarray(transform, dtype=np.float64)
    rot = t[..., :3, :3]
    cos = np.clip((np.trace(rot, axis1=-2, axis2=-1) - 1) / 2, -1.0, 1.0)
    theta = np.arccos(cos)
    vee = np.stack(
        [rot[..., 2, 1] - rot[..., 1, 2], rot[..., 0, 2] - rot[..., 2, 0], rot[..., 1, 0] - rot[..., 0, 1]],
        axis=-1,
    )
    a, b, c = _coefficients(theta)
    w = vee / (2 * a[..., None])
    k = _hat(w)
    # V^-1 = I - K/2 + (1/t^2) (1 - a / (2 b)) K^2, with its series near 0 (1/12 + t^2/720)
    small = theta < 1e-4
    ts = np.where(small, 1.0, theta)
    d = np.where(small, 1 / 12 + theta * theta / 720, (1 - a / (2 * b)) / (ts * ts))
    vinv = np.eye(3) - 0.5 * k + d[..., None, None] * (k @ k)
    v = (vinv @ t[..., :3, 3, None])[..., 0]
    return np.concatenate([v, w], axis=-1)


@dataclass(frozen=True, eq=False)
class Trajectory:
    """``world_from_rig`` (T, 4, 4) float64 at strictly increasing ``times_ns`` (T,) int64; ``source`` names
    where the poses came from (for example 'poses', 'lidar odometry (kiss-icp)', 'sim truth')."""

    times_ns: np.ndarray
    world_from_rig: np.ndarray
    source: str = "poses"

    def __post_init__(self) -> None:
        t = np.asarray(self.times_ns, dtype=np.int64).reshape(-1)
        p = np.asarray(self.world_from_rig, dtype=np.float64)
        if p.ndim != 3 or p.shape[1:] != (4, 4) or p.shape[0] != t.shape[0]:
            raise TrajectoryError(
                f"trajectory: world_from_rig must be (T, 4, 4) with one pose per time, got {p.shape} for "
                f"{t.shape[0]} times"
            )
        if t.shape[0] == 0:
            raise TrajectoryError("trajectory: needs at least one pose")
        if np.any(np.diff(t) <= 0):
            k = int(np.argmax(np.diff(t) <= 0)) + 1
            raise TrajectoryError(f"trajectory: times_ns must increase strictly; sample {k} does not")
        if not np.all(np.isfinite(p)):
            raise TrajectoryError("trajectory: poses must be finite")
        err = np.abs(p[:, :3, :3] @ np.swapaxes(p[:, :3, :3], 1, 2) - np.eye(3)).max(axis=(1, 2))
        if np.any(err > 1e-4) or np.any(np.abs(p[:, 3] - [0, 0, 0, 1]) > 1e-9):
            k = int(np.argmax((err > 1e-4) | np.any(np.abs(p[:, 3] - [0, 0, 0, 1]) > 1e-9, axis=1)))
            raise TrajectoryError(f"trajectory: pose {k} is not a rigid transform")
        t.setflags(write=False)
        p = p.copy()
        p.setflags(write=False)
        object.__setattr__(self, "times_ns", t)
        object.__setattr__(self, "world_from_rig", p)
        # twist of each interval, in the rig frame at its start (what exp() continues)
        if len(t) > 1:
            rel = np.einsum("nij,njk->nik", _invert_many(p[:-1]), p[1:])
            xi = se3_log(rel)
        else:
            xi = np.zeros((0, 6))
        xi.setflags(write=False)
        object.__setattr__(self, "_twists", xi)

    def __len__(self) -> int:
        return int(self.times_ns.shape[0])

    def pose_at(self, t_ns) -> np.ndarray:
        """``world_from_rig`` at time(s) ``t_ns``: (4, 4) for a scalar, (N, 4, 4) for an array."""
        scalar = np.ndim(t_ns) == 0
        q = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if len(self) == 1:
            out = np.broadcast_to(self.world_from_rig[0], (len(q), 4, 4)).copy()
            return out[0] if scalar else out
        k = np.clip(np.searchsorted(self.times_ns, q, side="right") - 1, 0, len(self) - 2)
        t0 = self.times_ns[k]
        span = (self.times_ns[k + 1] - t0).astype(np.float64)
        s = (q - t0).astype(np.float64) / span
        out = np.einsum("nij,njk->nik", self.world_from_rig[k], se3_exp(self._twists[k] * s[:, None]))
        return out[0] if scalar else out

    def relative(self, target_ns: int, source_ns) -> np.ndarray:
        """``rig(target)_from_rig(source)``: moves what the rig held at ``source_ns`` into the rig frame at
        ``target_ns``; (4, 4) or (N, 4, 4) as ``source_ns``."""
        target = invert(self.pose_at(int(target_ns)))
        src = self.pose_at(source_ns)
        return target @ src if np.ndim(source_ns) == 0 else np.einsum("ij,njk->nik", target, src)

    def velocity_at(self, t_ns: int) -> tuple[np.ndarray, np.ndarray]:
        """(linear velocity m/s, angular velocity rad/s), both in the rig frame, at ``t_ns``."""
        if len(self) == 1:
            return np.zeros(3), np.zeros(3)
        k = int(np.clip(np.searchsorted(self.times_ns, int(t_ns), side="right") - 1, 0, len(self) - 2))
        span_s = (self.times_ns[k + 1] - self.times_ns[k]) * 1e-9
        xi = self._twists[k] / span_s
        # the twist is in the frame at the interval start; rotate it into the frame at t
        rot = invert(self.world_from_rig[k]) @ self.pose_at(int(t_ns))
        r = rot[:3, :3].T
        return r @ xi[:3], r @ xi[3:]

    def window(self, start_ns: int, end_ns: int) -> Trajectory:
        """The samples with ``start_ns <= t <= end_ns`` (at least the two nearest, to keep interpolating)."""
        keep = (self.times_ns >= start_ns) & (self.times_ns <= end_ns)
        idx = np.flatnonzero(keep)
        if len(idx) < 2:
            lo = int(np.clip(np.searchsorted(self.times_ns, start_ns) - 1, 0, max(0, len(self) - 2)))
            idx = np.arange(lo, min(lo + 2, len(self)))
        return Trajectory(self.times_ns[idx], self.world_from_rig[idx], self.source)


def _invert_many(t: np.ndarray) -> np.ndarray:
    r = np.swapaxes(t[:, :3, :3], 1, 2)
    out = np.zeros_like(t)
    out[:, :3, :3] = r
    out[:, :3, 3] = -(r @ t[:, :3, 3, None])[..., 0]
    out[:, 3, 3] = 1.0
    return out
