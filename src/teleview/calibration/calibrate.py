"""Target-based calibration from given correspondences (detection is separate: see ``detect``).

``calibrate`` solves one camera; ``calibrate_rig`` solves several cameras jointly (stereo, multi-camera, or
cameras rigidly mounted on a moving rig) in one bundle adjustment. Start values come from OpenCV
(``cv2.calibrateCamera`` / ``cv2.fisheye.calibrate`` per camera); the joint refinement, outlier rejection and the
uncertainties are ours (``bundle``). Board points in metres, pixels in the project convention (OpenCV's).

The lens model (``model``, ``fix``; see :func:`models.lens_model`) chooses the free coefficients (Zhang's
``k1k2``, ``k1k2k3``, ``pinhole4``, ``pinhole5``, ``rational8``, ``fisheye``) and holds any parameter at a given value.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field

import numpy as np

from teleview.errors import UserError
from teleview.geometry import CameraModel, invert
from teleview.rig import CameraSpec, Rig

from .bundle import BundleProblem, BundleResult, bundle_adjust, initial_chain
from .models import LensModel, camera_from_params, lens_model, param_names

__all__ = [
    "CalibrationError",
    "View",
    "CameraCalibration",
    "RigCalibration",
    "calibrate",
    "calibrate_rig",
    "MIN_VIEWS",
]

#: fewest views of a board a camera needs (Zhang: three homographies fix the five intrinsics; we ask for one more)
MIN_VIEWS = 4
#: fewest corners in a view
MIN_CORNERS = 6
#: smallest spread of board orientations, degrees, below which the set is degenerate (all boards parallel)
MIN_TILT_SPREAD_DEG = 3.0


class CalibrationError(UserError, ValueError):
    """The input cannot give a calibration (too few views, mismatched sizes, a degenerate set); the message says why."""


@dataclass(frozen=True, eq=False)
class View:
    """One image of the board: which ``camera`` took it, which board placement ``frame`` it shows, and at which
    rig position ``station`` (one station unless the cameras move together on a rig); (N, 3) board points in
    metres and (N, 2) pixels."""

    camera: str
    frame: str
    object_points: np.ndarray
    image_points: np.ndarray
    station: str = "0"


@dataclass
class RigCalibration:
    """A joint calibration. ``cameras[name].world_from_camera`` is ``rig_from_camera`` with the rig frame at the
    first camera at the first station. ``std[name]`` maps each intrinsic parameter to its standard deviation (0 for
    a held one). ``model`` is the parameter layout, ``lens`` the lens model solved for (free and held parameters)."""

    model: str
    cameras: dict[str, CameraModel]
    std: dict[str, dict[str, float]]
    rms_px: dict[str, float]
    camera_names: list[str]
    station_names: list[str]
    frame_names: list[str]
    problem: BundleProblem
    result: BundleResult
    views: list[View] = field(repr=False, default_factory=list)
    lens: LensModel | None = None

    def camera_in_world(self, camera: str, station: str) -> np.ndarray:
        """``world_from_camera`` of ``camera`` at rig position ``station`` (world = first camera at first station)."""
        m = self.camera_names.index(camera)
        s = self.station_names.index(station)
        return invert(self.result.camera_from_rig[m] @ self.result.rig_from_world[s])

    def camera_from_camera(self, target: str, source: str) -> np.ndarray:
        """``target_from_source`` between two cameras of the rig (metres)."""
        m_t, m_s = self.camera_names.index(target), self.camera_names.index(source)
        return self.result.camera_from_rig[m_t] @ invert(self.result.camera_from_rig[m_s])

    def intrinsic_covariance(self, camera: str) -> np.ndarray:
        return self.result.intrinsic_covariance(self.camera_names.index(camera))

    def pose_std(self, camera: str) -> np.ndarray | None:
        """(rx, ry, rz rad, tx, ty, tz m) standard deviations of ``camera_from_rig`` (None for the first camera)."""
        return self.result.pose_std("mount", self.camera_names.index(camera))

    def to_rig(self, name: str = "rig", rate_hz: float = 25.0) -> Rig:
        return Rig(name, {n: CameraSpec(c, rate_hz=rate_hz) for n, c in self.cameras.items()})


@dataclass
class CameraCalibration:
    """One camera's calibration: ``camera`` (pose = identity), ``rms_px``, ``std`` per parameter,
    ``camera_from_board`` per view, ``per_view_rms_px`` and the corner ``inliers`` per view."""

    camera: CameraModel
    rms_px: float
    std: dict[str, float]
    covariance: np.ndarray
    camera_from_board: list[np.ndarray]
    per_view_rms_px: np.ndarray
    inliers: list[np.ndarray]
    rig: RigCalibration = field(repr=False)


def _as_points(a, shape_tail: tuple[int, ...], what: str) -> np.ndarray:
    arr = np.asarray(a, dtype=np.float64)
    if arr.ndim == 3 and arr.shape[1] == 1:  # OpenCV's (N, 1, k)
        arr = arr[:, 0, :]
    if arr.ndim != 2 or arr.shape[1:] != shape_tail or not np.all(np.isfinite(arr)):
        raise CalibrationError(f"{what}: expected finite (N, {shape_tail[0]}) points, got shape {arr.shape}")
    return arr


def _check_size(size, what: str) -> tuple[int, int]:
    try:
        w, h = (int(s) for s in size)
    except (TypeError, ValueError):
        raise CalibrationError(f"{what}: image size must be (width, height), got {size!r}") from None
    if w <= 0 or h <= 0:
        raise CalibrationError(f"{what}: image size must be positive, got {w}x{h}")
    return w, h


def tilt_spread_deg(camera_from_board: list[np.ndarray]) -> float:
    """Largest angle between the board normals (z axes) of any two views, degrees. Near 0 means all boards are
    parallel, the degenerate case of Zhang's method (focal length and distance cannot be told apart). Judged on
    the solved poses: homographies alone mislead under strong lens distortion."""
    n = np.array([t[:3, 2] for t in camera_from_board])
    if len(n) < 2:
        return 0.0
    return float(np.degrees(np.arccos(np.clip(np.abs(n @ n.T), -1, 1).min())))


def _opencv_flags(lens: LensModel) -> tuple[int, bool]:
    """OpenCV's flags for what ``lens`` holds, and whether a held value must come in as a guess
    (``CALIB_USE_INTRINSIC_GUESS``). Held parameters OpenCV cannot hold alone (one of p1, p2) are left to our
    solve, which holds them exactly."""
    import cv2

    held = lens.held_values()
    fish = lens.layout == "fisheye"
    ns = cv2.fisheye if fish else cv2
    flags = ns.CALIB_FIX_SKEW if fish else 0
    if lens.layout == "rational8":
        flags |= cv2.CALIB_RATIONAL_MODEL
    elif lens.layout == "pinhole4":
        flags |= cv2.CALIB_FIX_K3
    for i in range(1, 7):
        if f"k{i}" in held:
            flags |= getattr(ns, f"CALIB_FIX_K{i}")
    if "p1" in held and "p2" in held:
        flags |= cv2.CALIB_FIX_TANGENT_DIST if held["p1"] or held["p2"] else cv2.CALIB_ZERO_TANGENT_DIST
    if "cx" in held and "cy" in held:
        flags |= ns.CALIB_FIX_PRINCIPAL_POINT
    if "fx" in held and "fy" in held:
        flags |= ns.CALIB_FIX_FOCAL_LENGTH
    guess = any(v != 0 for v in held.values()) or any(n in held for n in ("fx", "fy", "cx", "cy"))
    return flags, guess


def _opencv_start(obj, img, size, lens: LensModel):
    """Intrinsics (parameter vector, held parameters at their values) and per-view camera_from_board from OpenCV's
    calibration with the flags of ``lens``."""
    import cv2

    from teleview.geometry import rotation_from_rvec

    model = lens.layout
    o32 = [o.astype(np.float32).reshape(-1, 1, 3) for o in obj]
    i32 = [p.astype(np.float32).reshape(-1, 1, 2) for p in img]
    flags, guess = _opencv_flags(lens)
    n = len(lens.names) - 4
    if guess:
        # held values go in as the guess: a first solve with the held coefficients at 0 gives the camera matrix
        p0, _ = _opencv_start(obj, img, size, lens_model(lens.name))
        p0 = lens.apply_held(
            np.concatenate([p0, np.zeros(max(0, len(lens.names) - len(p0)))])[: len(lens.names)]
        )
        k0 = np.array([[p0[0], 0, p0[2]], [0, p0[1], p0[3]], [0, 0, 1.0]])
        d0 = np.zeros(4 if model == "fisheye" else max(n, 5))
        d0[:n] = p0[4:]
    if model == "fisheye":
        crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 100, 1e-10)
        flags |= cv2.fisheye.CALIB_RECOMPUTE_EXTRINSIC
        if guess:
            flags |= cv2.fisheye.CALIB_USE_INTRINSIC_GUESS
        try:
            _, k, d, rvecs, tvecs = cv2.fisheye.calibrate(
                o32,
                i32,
                size,
                k0.copy() if guess else None,
                d0.reshape(4, 1).copy() if guess else None,
                flags=flags,
                criteria=crit,
            )
        except cv2.error:
            # OpenCV's fisheye start fails on some sets: start from a pinhole fit without distortion
            _, k, _, rvecs, tvecs = cv2.calibrateCamera(
                o32,
                i32,
                size,
                None,
                None,
                flags=cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K1 | cv2.CALIB_FIX_K2 | cv2.CALIB_FIX_K3,
            )
            d = np.zeros(4)
        params = np.concatenate([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], np.ravel(d)[:4]])
    else:
        if guess:
            flags |= cv2.CALIB_USE_INTRINSIC_GUESS
            _, k, d, rvecs, tvecs = cv2.calibrateCamera(o32, i32, size, k0.copy(), d0.copy(), flags=flags)
        else:
            _, k, d, rvecs, tvecs = cv2.calibrateCamera(o32, i32, size, None, None, flags=flags)
        params = np.concatenate([[k[0, 0], k[1, 1], k[0, 2], k[1, 2]], np.ravel(d)[:n]])
    # held parameters exactly at their values (OpenCV holds some only approximately or not at all)
    params = lens.apply_held(params)
    poses = []
    for rv, tv in zip(rvecs, tvecs, strict=True):
        t = np.eye(4)
        t[:3, :3] = rotation_from_rvec(np.ravel(rv))
        t[:3, 3] = np.ravel(tv)
        poses.append(t)
    return params, poses


def calibrate_rig(
    views: list[View],
    image_sizes: dict[str, tuple[int, int]],
    model: str | LensModel = "pinhole5",
    reject_outliers: bool = True,
    outlier_threshold: float = 5.0,
    fix: Mapping[str, float] | None = None,
) -> RigCalibration:
    """Calibrate all cameras of ``views`` jointly (one bundle adjustment over intrinsics, camera mounts, rig
    positions and board poses). A view's ``station`` names the rig position: views sharing a ``frame`` and a
    ``station`` were taken at the same time by cameras rigidly mounted together; views of one ``frame`` at different
    stations show the same (static) board placement from another rig position. ``model`` is a named lens model or
    a :class:`LensModel`; ``fix`` holds parameters at given values (``{"k3": 0.0, "cx": 320.0}``)."""
    import cv2

    try:
        lens = lens_model(model, fix)
    except ValueError as exc:
        raise CalibrationError(str(exc)) from None
    model = lens.layout
    if not views:
        raise CalibrationError("no views to calibrate from")
    cams = list(dict.fromkeys(v.camera for v in views))
    stations = list(dict.fromkeys(v.station for v in views))
    frames = list(dict.fromkeys(v.frame for v in views))
    obj, img = [], []
    seen = set()
    for v in views:
        o = _as_points(v.object_points, (3,), f"view {v.camera}/{v.frame}: object points")
        p = _as_points(v.image_points, (2,), f"view {v.camera}/{v.frame}: image points")
        if len(o) != len(p):
            raise CalibrationError(
                f"view {v.camera}/{v.frame}: {len(o)} board points but {len(p)} image points"
            )
        if len(o) < MIN_CORNERS:
            raise CalibrationError(
                f"view {v.camera}/{v.frame}: {len(o)} corners, need at least {MIN_CORNERS}"
            )
        key = (v.camera, v.frame, v.station)
        if key in seen:
            raise CalibrationError(f"view {v.camera}/{v.frame} at station {v.station} given twice")
        seen.add(key)
        obj.append(o)
        img.append(p)
    sizes = {}
    for c in cams:
        if c not in image_sizes:
            raise CalibrationError(f"camera {c!r}: no image size given")
        sizes[c] = _check_size(image_sizes[c], f"camera {c!r}")
    group = np.array([cams.index(v.camera) for v in views])
    problem = BundleProblem(
        model,
        obj,
        img,
        group,
        group.copy(),
        np.array([stations.index(v.station) for v in views]),
        np.array([frames.index(v.frame) for v in views]),
    )
    intr0 = []
    poses0: list[np.ndarray | None] = [None] * len(views)
    for gi, c in enumerate(cams):
        idx = np.flatnonzero(group == gi)
        if len(idx) < MIN_VIEWS:
            raise CalibrationError(f"camera {c!r}: {len(idx)} views of the board, need at least {MIN_VIEWS}")
        try:
            params, poses = _opencv_start([obj[i] for i in idx], [img[i] for i in idx], sizes[c], lens)
        except cv2.error as exc:
            raise CalibrationError(
                f"camera {c!r}: OpenCV could not start the calibration ({exc.err})"
            ) from None
        spread = tilt_spread_deg(poses)
        if spread < MIN_TILT_SPREAD_DEG:
            raise CalibrationError(
                f"camera {c!r}: degenerate set: the board orientations differ by at most {spread:.1f} degrees "
                f"(all views parallel); tilt the board by {MIN_TILT_SPREAD_DEG:.0f} degrees or more between views"
            )
        intr0.append(params)
        for i, t in zip(idx, poses, strict=True):
            poses0[i] = t
    mounts, stat, boards = initial_chain(problem, poses0)  # type: ignore[arg-type]
    res = bundle_adjust(
        problem,
        np.array(intr0),
        mounts,
        stat,
        boards,
        reject_outliers,
        outlier_threshold,
        free=lens.free_mask(),
    )
    names = param_names(model)
    cameras, std, rms = {}, {}, {}
    for gi, c in enumerate(cams):
        cameras[c] = camera_from_params(
            res.intrinsics[gi], model, sizes[c], c, invert(res.camera_from_rig[gi])
        )
        sd = res.intrinsic_std(gi)
        std[c] = {n: float(s) for n, s in zip(names, sd, strict=True)}
        r = np.concatenate([res.residuals_px[i][res.inliers[i]] for i in np.flatnonzero(group == gi)])
        rms[c] = float(np.sqrt(np.mean(np.sum(r**2, axis=1))))
    return RigCalibration(model, cameras, std, rms, cams, stations, frames, problem, res, list(views), lens)


def calibrate(
    object_points,
    image_points,
    image_size: tuple[int, int],
    model: str | LensModel = "pinhole5",
    name: str = "camera",
    reject_outliers: bool = True,
    outlier_threshold: float = 5.0,
    fix: Mapping[str, float] | None = None,
) -> CameraCalibration:
    """Calibrate one camera from per-view correspondences: ``object_points[i]`` (N_i, 3) board points in metres,
    ``image_points[i]`` (N_i, 2) pixels, ``image_size`` (width, height). ``model`` is a named lens model:
    ``k1k2`` (Zhang's), ``k1k2k3``, ``pinhole4``, ``pinhole5``, ``rational8``, ``fisheye``, or a
    :class:`~teleview.calibration.models.LensModel`; ``fix`` holds parameters at given values, e.g.
    ``{"k3": 0.0}`` or ``{"cx": 319.5, "cy": 239.5}`` (see :func:`~teleview.calibration.models.lens_model`)."""
    if len(object_points) != len(image_points):
        raise CalibrationError(
            f"{len(object_points)} object-point sets but {len(image_points)} image-point sets"
        )
    views = [
        View(name, str(i), o, p) for i, (o, p) in enumerate(zip(object_points, image_points, strict=True))
    ]
    rig = calibrate_rig(views, {name: image_size}, model, reject_outliers, outlier_threshold, fix)
    res, prob = rig.result, rig.problem
    per_view = np.array(
        [
            np.sqrt(np.mean(np.sum(r[m] ** 2, axis=1)))
            for r, m in zip(res.residuals_px, res.inliers, strict=True)
        ]
    )
    return CameraCalibration(
        rig.cameras[name].with_pose(np.eye(4)),
        rig.rms_px[name],
        rig.std[name],
        res.intrinsic_covariance(0),
        [res.camera_from_board(prob, i) for i in range(len(views))],
        per_view,
        res.inliers,
        rig,
    )


#: default way to read (camera, frame) from an image file name: trailing digits are the frame, the rest the camera
DEFAULT_NAME_PATTERN = r"(?P<camera>.*?)[_-]?(?P<frame>\d+)$"


def views_from_detections(detections, name_pattern: str = DEFAULT_NAME_PATTERN):
    """Group detections into views by file name (``name_pattern`` is matched against the file stem and must name
    the groups ``camera`` and ``frame``; ``station`` is optional). Returns (views, image_sizes). All images of one
    camera must have the same size."""
    import re
    from pathlib import Path

    try:
        rx = re.compile(name_pattern)
    except re.error as exc:
        raise CalibrationError(f"name pattern {name_pattern!r} is not a regular expression: {exc}") from None
    if not {"camera", "frame"} <= set(rx.groupindex):
        raise CalibrationError(
            f"name pattern {name_pattern!r} must have named groups (?P<camera>...) and (?P<frame>...)"
        )
    views, sizes, first = [], {}, {}
    for d in detections:
        stem = Path(d.name).stem
        m = rx.fullmatch(stem)
        if m is None:
            raise CalibrationError(f"{d.name}: file name does not match the name pattern {name_pattern!r}")
        cam = m.group("camera") or "camera"
        station = m.groupdict().get("station") or "0"
        if cam in sizes and tuple(sizes[cam]) != tuple(d.image_size):
            raise CalibrationError(
                f"{d.name}: image size {d.image_size[0]}x{d.image_size[1]} differs from camera {cam!r}'s "
                f"{sizes[cam][0]}x{sizes[cam][1]} (first seen in {first[cam]}); one camera's images must share a size"
            )
        sizes.setdefault(cam, tuple(d.image_size))
        first.setdefault(cam, d.name)
        views.append(View(cam, m.group("frame"), d.object_points, d.image_points, station))
    return views, sizes
