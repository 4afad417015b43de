"""The immersive mode on a live rig: any source with a stereo pair (two cameras looking the same way, side by side),
its two eyes on per-eye projection spheres from the rig's calibration, and depth-aiding AR placed from the live depth.

:func:`stereo_pair` picks the pair (or checks the one a user names). :class:`LiveStereo` holds the pair's spheres and,
per stereo frame, what the page draws over it; :class:`StereoPairSource` wraps the source: it pairs the two cameras'
newest frames into one side-by-side frame (camera ``stereo``, left eye in columns [0, W), right eye in [W, 2W)) and
feeds each lidar scan to the depth.

The depth the AR stands on is the newest lidar scan in the rig frame (the machine's base frame, z up). Points on the
floor (within ``FLOOR_CLEARANCE_M`` of the scan's 1st percentile of height) and inside the rig's occluder boxes are not
obstacles; of the obstacle points that both cameras see, inside the middle of the left image, the nearest is the
target:

- A1: a ring on the target, on each eye's ray through the target's pixel in that eye, at the stereo distance
  (:func:`teleview.immersive.stereo_anchor`), so both eyes fuse it at the target's depth;
- A2: a top-down map of the obstacle points around the machine (cells of ``GRID_CELL_M``, forward up), the target's
  cell first;
- A3: the target's offset from the machine in the rig frame (x forward, y left, z up, metres).
"""

from __future__ import annotations

import collections
import threading
import time
from dataclasses import dataclass

import numpy as np

from teleview.errors import UserError
from teleview.geometry import CameraModel, invert, transform_points
from teleview.rig import CameraSpec, Rig
from teleview.sensors import Frame, LatestFrames, Sample, Scan, Source
from teleview.workers import LatestWorker

from .ar import grid_map, xyz_distance
from .remote import SPHERE_RADIUS_M, RemoteTask, viewpoint_hello

__all__ = [
    "LiveStereo",
    "StereoPairSource",
    "StereoPairError",
    "stereo_pair",
    "obstacle_points",
    "nearest_target",
    "LIVE_VIEWPOINT",
]

LIVE_VIEWPOINT = "rig"
GRID_CELL_M = 1.0
GRID_HALF_CELLS = 8
#: points this far above the floor (the scan's 1st percentile of height) and more are obstacles
FLOOR_CLEARANCE_M = 0.3
#: the target is searched in the machine's path: ahead (rig x), within this distance of its centre line (rig y)
PATH_HALF_WIDTH_M = 1.5
#: ... and below this height above the floor
PATH_HEIGHT_M = 3.0
MIN_TARGET_DISTANCE_M = 0.5
#: lidar returns this close to an occluder box (the machine's boom) belong to it
OCCLUDER_MARGIN_M = 0.15
#: two cameras whose optical axes differ by more than this are not a stereo pair
MAX_AXIS_ANGLE_DEG = 10.0


class StereoPairError(UserError, ValueError):
    """The rig has no stereo pair (or not the one named); the text says what it has."""


def _pair_quality(rig: Rig, a: str, b: str) -> tuple[float, str, str] | None:
    """(baseline m, left, right) when ``a`` and ``b`` form a side-by-side pair looking the same way, else None."""
    ca, cb = rig.camera(a), rig.camera(b)
    za, zb = ca.world_from_camera[:3, 2], cb.world_from_camera[:3, 2]
    if np.degrees(np.arccos(np.clip(za @ zb, -1, 1))) > MAX_AXIS_ANGLE_DEG:
        return None
    if (ca.width, ca.height) != (cb.width, cb.height):
        return None
    offset = transform_points(ca.camera_from_world, cb.centre_in_world[None])[0]  # b in a's camera frame
    baseline = float(np.linalg.norm(offset))
    if baseline < 1e-3 or abs(offset[0]) < 0.8 * baseline:  # side by side: along the cameras' x axis
        return None
    return (baseline, a, b) if offset[0] > 0 else (baseline, b, a)


def stereo_pair(rig: Rig, pair: tuple[str, str] | None = None) -> tuple[str, str]:
    """(left, right) camera names of the rig's stereo pair: ``pair`` (either order) when given and valid, else the
    pair of the last-listed cameras that form one (KITTI's raw rig: cam2/cam3, its colour pair). Two cameras form a
    pair when they look the same way (axes within 10 degrees), have the same image size and sit side by side (mostly
    along the cameras' x axis); the left one is the one with the other on its right."""
    names = list(rig.cameras)
    if pair is not None:
        missing = [c for c in pair if c not in rig.cameras]
        if missing:
            raise StereoPairError(f"no camera {missing} in rig {rig.name!r}; it has {names}")
        q = _pair_quality(rig, *pair)
        if q is None:
            raise StereoPairError(
                f"cameras {list(pair)} are not a stereo pair: they must have the same image size, look the same "
                f"way (axes within {MAX_AXIS_ANGLE_DEG:g} degrees) and sit side by side"
            )
        return q[1], q[2]
    found = [q for i, a in enumerate(names) for b in names[i + 1 :] if (q := _pair_quality(rig, a, b))]
    if not found:
        raise StereoPairError(
            f"rig {rig.name!r} has no stereo pair (cameras {names}): the immersive mode needs two cameras of the "
            "same size looking the same way, side by side"
        )
    found.sort(key=lambda q: -(names.index(q[1]) + names.index(q[2])))
    return found[0][1], found[0][2]


@dataclass(frozen=True)
class LiveViewpoint:
    """The rig's stereo pair, as the page's one viewpoint (poses: world = the rig frame)."""

    name: str
    left: CameraModel
    right: CameraModel

    @property
    def baseline_m(self) -> float:
        return float(np.linalg.norm(self.right.centre_in_world - self.left.centre_in_world))


def _affine(target_from_source: np.ndarray, points: np.ndarray) -> np.ndarray:
    """(N, 3) float32 points moved by a 4x4 transform, column by column (no BLAS call: on a loaded machine a
    threaded matrix product of N x 3 by 3 x 3 costs tens of ms)."""
    t = np.asarray(target_from_source, np.float32)
    x, y, z = points[:, 0], points[:, 1], points[:, 2]
    out = np.empty((len(points), 3), np.float32)
    for i in range(3):
        out[:, i] = x * t[i, 0] + y * t[i, 1] + z * t[i, 2] + t[i, 3]
    return out


def obstacle_points(rig: Rig, scan: Scan) -> np.ndarray:
    """The scan's points in the rig frame that stand clear of the floor (``FLOOR_CLEARANCE_M`` above the scan's
    1st percentile of height) and lie outside the rig's occluders (grown by ``OCCLUDER_MARGIN_M``)."""
    lidar = rig.lidars.get(scan.lidar)
    if lidar is None:
        return np.zeros((0, 3))
    p = _affine(lidar.rig_from_lidar, np.asarray(scan.points, np.float32))
    p = p[np.isfinite(p).all(axis=1)]
    if len(p) == 0:
        return np.zeros((0, 3))
    z = p[:, 2]
    floor_z = float(np.partition(z, len(z) // 100)[len(z) // 100])  # the 1st percentile of height
    p = p[(z > floor_z + FLOOR_CLEARANCE_M) & (z < floor_z + PATH_HEIGHT_M)]
    for (
        box
    ) in rig.occluders.values():  # the box grown by a margin: returns from its surface are the rig's own
        q = np.abs(_affine(invert(box.rig_from_box), p))
        half = (np.asarray(box.size_m) / 2 + OCCLUDER_MARGIN_M).astype(np.float32)
        p = p[(q[:, 0] > half[0]) | (q[:, 1] > half[1]) | (q[:, 2] > half[2])]
    return p.astype(np.float64)


def nearest_target(vp: LiveViewpoint, points_in_rig: np.ndarray) -> np.ndarray | None:
    """The nearest of ``points_in_rig`` (to the left camera) in the machine's path (ahead, within
    ``PATH_HALF_WIDTH_M`` of rig y = 0) that both cameras see, at least ``MIN_TARGET_DISTANCE_M`` in front of
    them; None when there is none."""
    p = np.asarray(points_in_rig, np.float64).reshape(-1, 3)
    cw = vp.left.camera_from_world
    ahead = p @ cw[2, :3] + cw[2, 3] > MIN_TARGET_DISTANCE_M
    points_in_rig = p[ahead & (p[:, 0] > 0) & (np.abs(p[:, 1]) <= PATH_HALF_WIDTH_M)]
    if len(points_in_rig) == 0:
        return None
    pl, zl = vp.left.project(points_in_rig)
    pr, zr = vp.right.project(points_in_rig)
    ok = (
        (zl > MIN_TARGET_DISTANCE_M)
        & (zr > MIN_TARGET_DISTANCE_M)
        & vp.left.in_image(pl)
        & vp.right.in_image(pr)
    )
    if not ok.any():
        return None
    idx = np.flatnonzero(ok)
    dist = np.linalg.norm(points_in_rig[idx] - vp.left.centre_in_world, axis=1)
    # robust against a stray return: the point nearest the 2nd percentile of distance
    d2 = np.percentile(dist, 2)
    return points_in_rig[idx[np.argmin(np.abs(dist - d2))]].copy()


class _Metrics:
    targets_reached = 0


class _Run:
    metrics = _Metrics()
    active = None


class _NoDeadMan:
    trips = 0
    timeout_s = 0.0


class LiveStereo:
    """The stereo pair of a live rig as the immersive page's scene: spheres from the calibration, and per stereo
    frame (by its capture time on the rig clock) the AR state from the newest depth. Nothing is driven: the page's
    drive messages are counted and ignored."""

    live = True

    def __init__(self, rig: Rig, left: str, right: str, source_name: str = "live"):
        self.rig = rig
        self.left_name, self.right_name = left, right
        self.source_name = source_name
        self.viewpoints = {LIVE_VIEWPOINT: LiveViewpoint(LIVE_VIEWPOINT, rig.camera(left), rig.camera(right))}
        self.viewpoint = LIVE_VIEWPOINT
        self.augmentation = "A1"
        self.targets: list = []
        self.run = _Run()
        self.deadman = _NoDeadMan()
        self.stale_commands = 0
        self.drive_ignored = 0
        self.scans = 0
        self.frame_id = 0
        self.presented_id: int | None = None
        self._lock = threading.Lock()
        self._target: np.ndarray | None = None
        self._ar: dict = {"anchors": None, "xyz_m": None, "active": None, "grid": None}
        self._states: collections.OrderedDict[int, dict] = collections.OrderedDict()
        self.depth_ms: collections.deque[float] = collections.deque(maxlen=100)

    # -- what the server calls ----------------------------------------------------------------------------------
    def drive(self, seq: int, throttle: float, steer: float) -> bool:
        self.drive_ignored += 1
        return False

    def new_controller(self) -> None:
        pass

    def presented(self, frame_id: int) -> None:
        self.presented_id = frame_id

    def set_viewpoint(self, name: str) -> None:
        if name not in self.viewpoints:
            raise ValueError(f"viewpoint must be {LIVE_VIEWPOINT!r} on a live rig, got {name!r}")

    def set_augmentation(self, name: str) -> None:
        from .control import AUGMENTATIONS

        if name not in AUGMENTATIONS:
            raise ValueError(f"augmentation must be one of {list(AUGMENTATIONS)}, got {name!r}")
        self.augmentation = name

    def frame_state(self, t_ns: int) -> dict | None:
        with self._lock:
            return self._states.get(t_ns)

    def latest_state(self) -> dict | None:
        """The newest stereo frame's AR state."""
        with self._lock:
            return next(reversed(self._states.values()), None)

    def snapshot(self) -> dict:
        return {
            "source": self.source_name,
            "pair": [self.left_name, self.right_name],
            "viewpoint": self.viewpoint,
            "augmentation": self.augmentation,
            "scans": self.scans,
            "target_in_rig_m": None if self._target is None else np.round(self._target, 3).tolist(),
            "drive_ignored": self.drive_ignored,
            "depth_ms": round(float(np.median(self.depth_ms)), 2) if self.depth_ms else None,
        }

    def hello(self) -> dict:
        vp = self.viewpoints[LIVE_VIEWPOINT]
        return {
            "live": True,
            "source": self.source_name,
            "pair": [self.left_name, self.right_name],
            "drive": False,
            "viewpoints": {LIVE_VIEWPOINT: viewpoint_hello(vp)},
            "augmentations": ["none", "A1", "A2", "A3"],
            "viewpoint": LIVE_VIEWPOINT,
            "augmentation": self.augmentation,
            "sphere_radius_m": SPHERE_RADIUS_M,
            "targets": 0,
            "grid": {"cell_m": GRID_CELL_M, "half_cells": GRID_HALF_CELLS},
        }

    # -- what the source calls ----------------------------------------------------------------------------------
    def on_scan(self, scan: Scan) -> None:
        """The newest depth: the scan's obstacles, the target, and what the AR draws for it (once per scan; every
        stereo frame until the next scan carries it)."""
        t0 = time.perf_counter()
        vp = self.viewpoints[LIVE_VIEWPOINT]
        pts = obstacle_points(self.rig, scan)
        target = nearest_target(vp, pts)
        ar: dict = {"anchors": None, "xyz_m": None, "active": None}
        if target is not None:
            ar["anchors"] = RemoteTask.anchors(vp, target)
            ar["xyz_m"] = np.round(xyz_distance(np.eye(4), target), 3).tolist()
            ar["target_in_world"] = np.round(target, 4).tolist()
            ar["active"] = 0
        listed: list = []
        if len(pts):
            # the map's cells: each obstacle point's cell (row, col), once
            cells = grid_map(np.eye(4), pts, GRID_CELL_M, GRID_HALF_CELLS)
            cells = cells[cells[:, 0] >= 0]
            n = 2 * GRID_HALF_CELLS
            flat = np.unique(cells[:, 0] * n + cells[:, 1])
            listed = [[int(k // n), int(k % n)] for k in flat]
        if target is not None:
            tc = grid_map(np.eye(4), target[None], GRID_CELL_M, GRID_HALF_CELLS)[0].tolist()
            listed = [tc] + [c for c in listed if c != tc]
        ar["grid"] = {"cells": listed, "half_cells": GRID_HALF_CELLS, "cell_m": GRID_CELL_M}
        with self._lock:
            self._target, self._ar = target, ar
            self.scans += 1
        self.depth_ms.append((time.perf_counter() - t0) * 1e3)

    def on_pair(self, t_ns: int) -> dict:
        """The AR state of the stereo frame captured at ``t_ns`` (rig clock), kept for the server to send."""
        with self._lock:
            self.frame_id += 1
            st = {
                "frame_id": self.frame_id,
                "viewpoint": LIVE_VIEWPOINT,
                "augmentation": self.augmentation,
                "applied_seq": -1,
                "vehicle": None,
                "reached": 0,
                "touched": None,
                "depth_scans": self.scans,
                **self._ar,
            }
            self._states[t_ns] = st
            while len(self._states) > 64:
                self._states.popitem(last=False)
            return st


class StereoPairSource(Source):
    """``source``'s stereo pair as one side-by-side frame per capture instant (camera ``stereo``); its lidar scans
    go to ``live.on_scan`` on a thread of their own (the newest waiting scan replaces an older one, counted in
    ``scans_skipped``), so the frames never wait for the depth, and are not passed on. A pair is the two cameras'
    newest frames when their capture times are within half a frame period of each other."""

    def __init__(self, source: Source, live: LiveStereo):
        self.source = source
        self.live = live
        left = source.rig.cameras[live.left_name]
        cam = left.model
        k = np.array(cam.K)
        stereo = CameraModel("stereo", 2 * cam.width, cam.height, k, np.zeros(5))
        self.rig = Rig(f"{source.rig.name}_stereo", {"stereo": CameraSpec(stereo, left.rate_hz)})
        self._tolerance_ns = int(0.5e9 / max(left.rate_hz, 1e-3))
        self._latest = LatestFrames()
        self._seq = 0
        self.unpaired = 0
        self.bad = 0
        #: wall time of building each side-by-side frame and its AR state (ms)
        self.render_ms: collections.deque[float] = collections.deque(maxlen=100)
        self._worker = LatestWorker(live.on_scan, "teleview-immersive-depth")

    @property
    def scans_skipped(self) -> int:
        """Scans replaced by a newer one before the depth thread got to them."""
        return self._worker.skipped

    @property
    def scan_errors(self) -> int:
        """Scans whose depth and AR placement failed (counted; the stream goes on)."""
        return self._worker.errors

    def _give_scan(self, scan: Scan) -> None:
        self._worker.submit(scan)

    @property
    def finished(self) -> bool:  # type: ignore[override]
        return bool(self.source.finished)

    def streams(self):
        return Source.streams(self)

    def read(self, timeout_s: float | None = None) -> Sample | None:
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        while True:
            left_ = None if deadline is None else max(0.0, deadline - time.monotonic())
            sample = self.source.read(left_)
            if sample is None:
                return None
            if isinstance(sample, Scan):
                self._give_scan(sample)
                continue
            if sample.camera not in (self.live.left_name, self.live.right_name):
                continue
            self._latest.add(sample)
            fl, fr = self._latest.frames.get(self.live.left_name), self._latest.frames.get(self.live.right_name)
            if fl is None or fr is None:
                continue
            if abs(fl.capture_ns - fr.capture_ns) > self._tolerance_ns:
                self.unpaired += 1
                continue
            t0 = time.perf_counter()
            if fl.image.shape != fr.image.shape:
                self.bad += 1
                continue
            t_ns = max(fl.capture_ns, fr.capture_ns)
            image = np.concatenate([fl.image, fr.image], axis=1)
            self._latest.take((self.live.left_name, self.live.right_name))
            self.live.on_pair(t_ns)
            self.render_ms.append((time.perf_counter() - t0) * 1e3)
            self._seq += 1
            return Frame(image, "stereo", t_ns, self._seq)

    def close(self) -> None:
        self._worker.close()
        self.source.close()
