"""MineDrift: the simulated rig in a mine drift, rendering camera frames, lidar scans and their exact ground truth.

The machine stands still, so each camera's and the lidar's view of the static scene (tunnel and boom) is cast once,
exactly, at construction (and once per new virtual camera); every frame then casts only the moving objects against
those layers. Movers cast no shadows, so the static layers stay exact.

When the machine drives (``SimConfig.drive``), the drift frame is the world and the rig moves in it: every camera
frame casts its whole view at its capture time (seconds for a 1280x720 frame on two cores: use smaller cameras
for long runs), and every lidar column is cast from the rig's pose at that column's own time, so a sweep is
skewed as a real one is. ``world_from_rig(t_ns)`` and ``pose_trajectory(times_ns)`` give the exact poses.
"""

from __future__ import annotations

import math
from collections import OrderedDict
from dataclasses import dataclass, replace

import numpy as np

from teleview.geometry import (
    CameraModel,
    as_transform,
    invert,
    rotation_z,
    transform_directions,
    transform_points,
)
from teleview.motion import Trajectory, se3_exp
from teleview.rig import Rig
from teleview.sensors import Frame, Scan

from .config import SimConfig
from .lidar import LidarModel
from .movers import MOVER_FIELDS, MoverPath
from .render import (
    cast_static_parallel,
    cast_static_serial,
    composite_movers,
    lidar_movers,
)
from .scene import Scene, build_rig

__all__ = ["MineDrift", "GroundTruth", "StaticLayers"]

_MAX_CACHED_VIEWS = 8


@dataclass(frozen=True, eq=False)
class GroundTruth:
    """Exact ground truth of one camera view at one time.

    ``image`` (H, W, 3) uint8 RGB and ``depth`` (H, W) float32 metres along camera z (0 = nothing hit) as the
    camera sees it; ``occluder_mask`` (H, W) bool where the occluder is the visible surface; the same view without
    the occluder in ``image_without_occluder`` and ``depth_without_occluder``.
    """

    image: np.ndarray
    depth: np.ndarray
    occluder_mask: np.ndarray
    image_without_occluder: np.ndarray
    depth_without_occluder: np.ndarray
    camera: str = ""
    t_ns: int = 0


@dataclass(frozen=True, eq=False)
class StaticLayers:
    """One view's static scene: ray geometry, distances along rays and shaded images with and without the boom."""

    origin: np.ndarray
    dirs: np.ndarray  # (N, 3) unit rays in the rig frame
    dz_cam: np.ndarray  # (N,) camera-z component of each unit ray (depth = t * dz_cam)
    xn: np.ndarray  # (N,) undistorted normalised x of each pixel
    yn: np.ndarray
    t_with: np.ndarray  # (N,) distance to the nearest static surface, boom included (inf: none)
    t_without: np.ndarray
    img_with: np.ndarray  # (H, W, 3) uint8
    img_without: np.ndarray
    depth_with: np.ndarray  # (H, W) float32
    depth_without: np.ndarray
    boom_mask: np.ndarray  # (H, W) bool
    #: pixel -> undistorted normalised plane is monotone along rows and columns (no fold-over of the lens model)
    monotone: bool = True


def _view_key(cam: CameraModel) -> tuple:
    return (
        cam.width,
        cam.height,
        cam.model,
        cam.K.tobytes(),
        cam.dist.tobytes(),
        cam.world_from_camera.tobytes(),
    )


class MineDrift:
    """A deterministic mine drift with a rig (``rig``), cameras, a lidar, a boom and moving objects.

    ``render(camera, t_ns)`` renders any CameraModel (pose = rig_from_camera); ``ground_truth(name, t_ns)``,
    ``camera_frame(name, seq)``, ``lidar_scan(seq)`` and ``lidar_truth(seq)`` serve the configured sensors.
    ``warm_up`` compiles (or loads from numba's cache) every kernel at construction.
    """

    def __init__(self, cfg: SimConfig | None = None, *, warm_up: bool = True):
        self.cfg = cfg if cfg is not None else SimConfig()
        self.scene = Scene.build(self.cfg)
        self.rig: Rig = build_rig(self.cfg)
        self.paths = [MoverPath(m) for m in self.cfg.movers]
        self._views: OrderedDict[tuple, StaticLayers] = OrderedDict()
        self._camera_layers: dict[str, StaticLayers] = {}
        self._drive_setup()
        for c in self.cfg.cameras:
            model = self.rig.camera(c.name)
            if self.moving:
                self._check_inside(
                    transform_points(self.world_from_rig(0), model.centre_in_world), f"camera {c.name!r}"
                )
                continue
            self._check_inside(model.centre_in_world, f"camera {c.name!r}")
            self._camera_layers[c.name] = self._cast_view(model)
        self.lidar_model: LidarModel | None = None
        if self.cfg.lidar is not None:
            lc = self.cfg.lidar
            spec = self.rig.lidar(lc.name)
            self._check_inside(spec.rig_from_lidar[:3, 3], f"lidar {lc.name!r}")
            lm = LidarModel(lc, self.cfg.seed)
            self.lidar_model = lm
            self._lidar_origin = spec.rig_from_lidar[:3, 3].copy()
            self._lidar_dirs = np.ascontiguousarray(
                transform_directions(spec.rig_from_lidar, lm.directions_in_lidar)
            )
            t_tun, t_boom, _, _, refl_tun, refl_boom = self._cast_static(self._lidar_origin, self._lidar_dirs)
            use_boom = t_boom < t_tun
            self._lidar_t_static = np.where(use_boom, t_boom, t_tun)
            self._lidar_refl_static = np.where(use_boom, refl_boom, refl_tun).astype(np.float64)
            # the boom rides with the lidar: its hits stay the same whatever the machine's pose
            self._lidar_t_boom = t_boom
            self._lidar_refl_boom = refl_boom.astype(np.float64)
        if warm_up:
            self.warm_up()

    # -- the machine's motion -----------------------------------------------------------------------------------
    def _drive_setup(self) -> None:
        d = self.cfg.drive
        self.moving = d is not None
        if d is None:
            return
        self._seg_start_s = np.array([g[0] for g in d.segments], dtype=np.float64)
        self._seg_twist = np.array(
            [[g[1], 0.0, 0.0, 0.0, 0.0, math.radians(g[2])] for g in d.segments], dtype=np.float64
        )
        pose = as_transform(rotation_z(math.radians(d.heading_deg)), [d.start_m[0], d.start_m[1], 0.0])
        starts = [pose]
        for k in range(len(d.segments) - 1):
            dt = self._seg_start_s[k + 1] - self._seg_start_s[k]
            starts.append(starts[-1] @ se3_exp(dt * self._seg_twist[k]))
        self._seg_pose = np.stack(starts)

    def world_from_rig(self, t_ns):
        """The machine's exact pose in the drift frame at ``t_ns`` ((4, 4), or (N, 4, 4) for an array); the
        identity when it stands."""
        scalar = np.ndim(t_ns) == 0
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64))
        if not self.moving:
            out = np.broadcast_to(np.eye(4), (len(t), 4, 4)).copy()
        else:
            ts = t.astype(np.float64) * 1e-9
            k = np.clip(
                np.searchsorted(self._seg_start_s, ts, side="right") - 1, 0, len(self._seg_start_s) - 1
            )
            dt = ts - self._seg_start_s[k]
            out = np.einsum("nij,njk->nik", self._seg_pose[k], se3_exp(dt[:, None] * self._seg_twist[k]))
        return out[0] if scalar else out

    def leaves_drift_ns(self, horizon_s: float = 3600.0, step_s: float = 0.1) -> int | None:
        """When the driving machine first has a sensor (a camera or the lidar) outside the drift (ns, to
        ``step_s``), or None when it stands or stays inside for ``horizon_s``: a sim drive ends there."""
        if not self.moving:
            return None
        centres = [self.rig.camera(c.name).centre_in_world for c in self.cfg.cameras]
        if self.cfg.lidar is not None:
            centres.append(self.rig.lidar(self.cfg.lidar.name).rig_from_lidar[:3, 3])
        local = np.array(centres, dtype=np.float64)
        step = round(step_s * 1e9)
        for start in range(0, round(horizon_s * 1e9), step * 1000):
            times = np.arange(start, start + step * 1000, step, dtype=np.int64)
            poses = self.world_from_rig(times)
            world = np.einsum("nij,kj->nki", poses[:, :3, :3], local) + poses[:, None, :3, 3]
            for t, pts in zip(times, world, strict=True):
                if not all(self.scene.inside(p) for p in pts):
                    return int(t)
        return None

    def pose_trajectory(self, times_ns) -> Trajectory:
        """The exact poses at ``times_ns`` as a :class:`~teleview.motion.Trajectory` (source 'sim truth')."""
        t = np.asarray(times_ns, dtype=np.int64)
        return Trajectory(t, self.world_from_rig(t), "sim truth")

    def _scene_at(self, t_ns: int) -> Scene:
        """The scene arrays with the boom and the lights (both on the machine) placed in the drift frame."""
        s = self.scene
        w = self.world_from_rig(int(t_ns))
        lights = s.lights.copy()
        lights[:, :3] = transform_points(w, s.lights[:, :3])
        boom = s.boom
        if boom.shape[0] == 15:
            box_from_rig = as_transform(boom[:9].reshape(3, 3), boom[9:12])
            box_from_world = box_from_rig @ invert(w)
            boom = np.concatenate([box_from_world[:3, :3].ravel(), box_from_world[:3, 3], boom[12:]])
        return replace(s, boom=boom, lights=lights)

    # -- static layers ------------------------------------------------------------------------------------------
    def _check_inside(self, point, what: str) -> None:
        if not self.scene.inside(point):
            raise ValueError(
                f"{what}: centre {np.round(point, 3).tolist()} (rig frame, m) is not inside the drift"
            )

    def _cast_static(
        self, origin: np.ndarray, dirs: np.ndarray, parallel: bool = True, scene: Scene | None = None
    ):
        n = dirs.shape[0]
        t_tun = np.empty(n)
        t_boom = np.empty(n)
        rgb_tun = np.empty((n, 3), np.float32)
        rgb_boom = np.empty((n, 3), np.float32)
        refl_tun = np.empty(n, np.float32)
        refl_boom = np.empty(n, np.float32)
        s = self.scene if scene is None else scene
        kernel = cast_static_parallel if parallel else cast_static_serial
        kernel(
            np.ascontiguousarray(origin, dtype=np.float64),
            dirs,
            s.tun,
            s.rough_a,
            s.rough_w,
            s.rough_p,
            s.boom,
            s.lights,
            s.shading,
            t_tun,
            rgb_tun,
            refl_tun,
            t_boom,
            rgb_boom,
            refl_boom,
        )
        return t_tun, t_boom, rgb_tun, rgb_boom, refl_tun, refl_boom

    def _cast_view(self, cam: CameraModel, parallel: bool = True, scene: Scene | None = None) -> StaticLayers:
        h, w = cam.height, cam.width
        origin = cam.centre_in_world
        uv = cam.pixel_grid()
        xy = cam.undistort_normalised(cam.normalised_from_pixels(uv))
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        dirs = np.ascontiguousarray(transform_directions(cam.world_from_camera, d_cam))
        t_tun, t_boom, rgb_tun, rgb_boom, _, _ = self._cast_static(origin, dirs, parallel, scene)
        boom_front = t_boom < t_tun
        t_with = np.where(boom_front, t_boom, t_tun)
        dz = np.ascontiguousarray(d_cam[:, 2])

        def depth_of(t):
            d = np.where(np.isfinite(t), t * dz, 0.0).astype(np.float32)
            return d.reshape(h, w)

        def image_of(rgb):
            return np.clip(rgb + 0.5, 0, 255).astype(np.uint8).reshape(h, w, 3)

        img_without = image_of(rgb_tun)
        img_with = image_of(np.where(boom_front[:, None], rgb_boom, rgb_tun))
        layers = StaticLayers(
            origin=np.asarray(origin, dtype=np.float64),
            dirs=dirs,
            dz_cam=dz,
            xn=np.ascontiguousarray(xy[:, 0]),
            yn=np.ascontiguousarray(xy[:, 1]),
            t_with=t_with,
            t_without=t_tun,
            img_with=img_with,
            img_without=img_without,
            depth_with=depth_of(t_with),
            depth_without=depth_of(t_tun),
            boom_mask=boom_front.reshape(h, w),
            monotone=bool(
                np.all(np.diff(xy[:, 0].reshape(h, w), axis=1) > 0)
                and np.all(np.diff(xy[:, 1].reshape(h, w), axis=0) > 0)
            ),
        )
        for a in (
            layers.img_with,
            layers.img_without,
            layers.depth_with,
            layers.depth_without,
            layers.boom_mask,
        ):
            a.setflags(write=False)
        return layers

    def _layers_for(self, camera: CameraModel | str, t_ns: int = 0) -> tuple[CameraModel, StaticLayers]:
        if self.moving:
            return self._moving_layers(camera, int(t_ns))
        if isinstance(camera, str):
            if camera not in self._camera_layers:
                raise KeyError(f"sim rig has no camera {camera!r}; it has {sorted(self._camera_layers)}")
            return self.rig.camera(camera), self._camera_layers[camera]
        if not isinstance(camera, CameraModel):
            raise TypeError(
                f"render: camera must be a CameraModel or a camera name, got {type(camera).__name__}"
            )
        if camera.model != "pinhole":
            raise ValueError(
                f"render: camera {camera.name!r}: only pinhole cameras are rendered, got {camera.model!r}"
            )
        key = _view_key(camera)
        for name, layers in self._camera_layers.items():
            if _view_key(self.rig.camera(name)) == key:
                return camera, layers
        if key in self._views:
            self._views.move_to_end(key)
            return camera, self._views[key]
        self._check_inside(camera.centre_in_world, f"camera {camera.name!r}")
        layers = self._cast_view(camera)
        self._views[key] = layers
        while len(self._views) > _MAX_CACHED_VIEWS:
            self._views.popitem(last=False)
        return camera, layers

    def _moving_layers(self, camera: CameraModel | str, t_ns: int) -> tuple[CameraModel, StaticLayers]:
        if isinstance(camera, str):
            if camera not in self.rig.cameras:
                raise KeyError(f"sim rig has no camera {camera!r}; it has {sorted(self.rig.cameras)}")
            camera = self.rig.camera(camera)
        elif not isinstance(camera, CameraModel) or camera.model != "pinhole":
            raise TypeError("render: camera must be a pinhole CameraModel or a camera name")
        moved = camera.with_pose(self.world_from_rig(t_ns) @ camera.world_from_camera)
        self._check_inside(moved.centre_in_world, f"camera {camera.name!r} at {t_ns} ns")
        return moved, self._cast_view(moved, scene=self._scene_at(t_ns))

    # -- movers -------------------------------------------------------------------------------------------------
    def mover_rows(self, t_ns) -> np.ndarray:
        """Kernel rows of every mover at the times ``t_ns`` (scalar -> (M, F); array of T -> (T, M, F))."""
        t = np.atleast_1d(np.asarray(t_ns, dtype=np.int64)).astype(np.float64) * 1e-9
        out = np.zeros((len(t), len(self.paths), MOVER_FIELDS))
        for j, p in enumerate(self.paths):
            out[:, j] = p.rows(t)
        return out[0] if np.ndim(t_ns) == 0 else out

    def mover_positions(self, t_ns: int) -> dict[str, np.ndarray]:
        """(x, y, z) of each mover's reference point in the rig frame at ``t_ns`` (a person's feet, a vehicle's centre)."""
        rows = self.mover_rows(int(t_ns))
        return {m.name: rows[j, 1:4].copy() for j, m in enumerate(self.cfg.movers)}

    def _rects(self, cam: CameraModel, movers: np.ndarray) -> np.ndarray:
        """Per mover: bounds of its bounding box's corners on the undistorted normalised plane (flag 0: test all)."""
        rects = np.zeros((len(movers), 5))
        cfw = cam.camera_from_world
        signs = np.array(
            [[sx, sy, sz] for sx in (-1, 1) for sy in (-1, 1) for sz in (-1, 1)], dtype=np.float64
        )
        for j, m in enumerate(movers):
            c, s = m[4], m[5]
            if m[0] == 0.0:
                half = np.array([m[7], m[7], m[8]])
                centre = np.array([m[1], m[2], m[3] + m[8]])
            else:
                half = np.array([m[6], m[7], m[8]])
                centre = m[1:4]
            local = signs * (half * 1.001 + 1e-3)
            rot = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
            corners = centre + local @ rot.T
            pc = transform_points(cfw, corners)
            if np.all(pc[:, 2] > 1e-6):
                x = pc[:, 0] / pc[:, 2]
                y = pc[:, 1] / pc[:, 2]
                rects[j] = (1.0, x.min(), x.max(), y.min(), y.max())
        return rects

    def _window(self, cam: CameraModel, rects: np.ndarray, monotone: bool = True) -> np.ndarray:
        """Pixel window (row0, row1, col0, col1) holding every mover's image (the whole image if unsure).

        A rectangle on the undistorted normalised plane maps to a region bounded by the image of its edges
        while the lens model is a homeomorphism (``monotone``: no fold-over inside the image), so the edges are
        sampled densely and a 2-pixel margin added; otherwise the whole image is visited.
        """
        full = np.array([0, cam.height, 0, cam.width], dtype=np.int64)
        if len(rects) == 0:
            return np.zeros(4, dtype=np.int64)
        if not monotone or np.any(rects[:, 0] < 0.5):
            return full
        s = np.linspace(0.0, 1.0, 65)
        lo_u = lo_v = np.inf
        hi_u = hi_v = -np.inf
        for _, x0, x1, y0, y1 in rects:
            xs = np.concatenate(
                [x0 + (x1 - x0) * s, np.full_like(s, x1), x1 - (x1 - x0) * s, np.full_like(s, x0)]
            )
            ys = np.concatenate(
                [np.full_like(s, y0), y0 + (y1 - y0) * s, np.full_like(s, y1), y1 - (y1 - y0) * s]
            )
            uv = cam.pixels_from_normalised(cam.distort_normalised(np.column_stack([xs, ys])))
            if not np.all(np.isfinite(uv)):
                return full
            lo_u, hi_u = min(lo_u, uv[:, 0].min()), max(hi_u, uv[:, 0].max())
            lo_v, hi_v = min(lo_v, uv[:, 1].min()), max(hi_v, uv[:, 1].max())
        c0 = int(np.clip(np.floor(lo_u) - 2, 0, cam.width))
        c1 = int(np.clip(np.ceil(hi_u) + 3, 0, cam.width))
        r0 = int(np.clip(np.floor(lo_v) - 2, 0, cam.height))
        r1 = int(np.clip(np.ceil(hi_v) + 3, 0, cam.height))
        if c1 <= c0 or r1 <= r0:
            return np.zeros(4, dtype=np.int64)
        return np.array([r0, r1, c0, c1], dtype=np.int64)

    # -- cameras ------------------------------------------------------------------------------------------------
    def _compose(self, cam: CameraModel, layers: StaticLayers, t_ns: int, want_without: bool):
        s = self._scene_at(t_ns) if self.moving else self.scene
        img_with = layers.img_with.copy()
        depth_with = layers.depth_with.copy()
        if want_without:
            img_without = layers.img_without.copy()
            depth_without = layers.depth_without.copy()
            mask = layers.boom_mask.copy()
        else:
            img_without = np.empty((1, 1, 3), np.uint8)
            depth_without = np.empty((1, 1), np.float32)
            mask = np.empty((1, 1), np.bool_)
        if self.paths:
            movers = self.mover_rows(int(t_ns))
            rects = self._rects(cam, movers)
            window = self._window(cam, rects, layers.monotone)
            composite_movers(
                layers.origin,
                layers.dirs,
                layers.dz_cam,
                layers.xn,
                layers.yn,
                movers,
                rects,
                s.lights,
                s.shading,
                layers.t_with,
                layers.t_without,
                layers.boom_mask,
                img_with,
                depth_with,
                img_without,
                depth_without,
                mask,
                want_without,
                window,
            )
        return img_with, depth_with, img_without, depth_without, mask

    def render(
        self, camera: CameraModel | str, t_ns: int, with_occluder: bool = True
    ) -> tuple[np.ndarray, np.ndarray]:
        """Render any pinhole CameraModel (pose = rig_from_camera) or a rig camera by name at time ``t_ns``.

        Returns (image (H, W, 3) uint8 RGB, depth (H, W) float32 metres along camera z, 0 = nothing hit).
        """
        cam, layers = self._layers_for(camera, t_ns)
        if with_occluder:
            img, depth, _, _, _ = self._compose(cam, layers, t_ns, False)
            return img, depth
        _, _, img, depth, _ = self._compose(cam, layers, t_ns, True)
        return img, depth

    def ground_truth(self, camera: CameraModel | str, t_ns: int) -> GroundTruth:
        """Exact ground truth of a rig camera (by name) or any CameraModel at time ``t_ns``."""
        cam, layers = self._layers_for(camera, t_ns)
        img, depth, img_wo, depth_wo, mask = self._compose(cam, layers, t_ns, True)
        return GroundTruth(img, depth, mask, img_wo, depth_wo, cam.name, int(t_ns))

    def frame_time_ns(self, camera: str, seq: int) -> int:
        """Capture time (ns, rig clock) of frame ``seq`` of a camera: ``seq / rate_hz`` plus its sync offset."""
        c = self.cfg.camera(camera)
        return round(int(seq) * 1e9 / c.rate_hz) + int(c.sync_offset_ns)

    def camera_frame(self, camera: str, seq: int) -> Frame:
        """Frame ``seq`` of a rig camera as the camera sees it (boom and movers included)."""
        t = self.frame_time_ns(camera, seq)
        img, _ = self.render(camera, t)
        return Frame(img, camera, t, int(seq))

    # -- lidar --------------------------------------------------------------------------------------------------
    def _lidar(self) -> LidarModel:
        if self.lidar_model is None:
            raise KeyError("sim config has no lidar")
        return self.lidar_model

    def lidar_ranges(self, seq: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Exact ranges (m, inf = no hit), reflectivity and per-ray times (ns) of scan ``seq``, all rays."""
        lm = self._lidar()
        times = lm.point_times_ns(seq)
        if self.moving:
            return (*self._moving_lidar_ranges(seq), times)
        n = lm.n_rays
        out_t = self._lidar_t_static.copy()
        out_refl = self._lidar_refl_static.copy()
        if self.paths:
            col_times = lm.scan_start_ns(seq) + lm.column_offset_ns
            movers = np.ascontiguousarray(self.mover_rows(col_times))
            out_t = np.empty(n)
            out_refl = np.empty(n)
            s = self.scene
            lidar_movers(
                self._lidar_origin,
                self._lidar_dirs,
                lm.cfg.beams,
                movers,
                self._lidar_t_static,
                self._lidar_refl_static,
                s.lights,
                s.shading,
                out_t,
                out_refl,
            )
        return out_t, out_refl, times

    def _moving_lidar_ranges(self, seq: int) -> tuple[np.ndarray, np.ndarray]:
        """Exact ranges and reflectivity of scan ``seq`` with every column cast from the rig's pose at its time."""
        lm = self._lidar()
        b, c, n = lm.cfg.beams, lm.cfg.columns, lm.n_rays
        col_times = lm.scan_start_ns(seq) + lm.column_offset_ns
        w = self.world_from_rig(col_times)
        origins = np.ascontiguousarray(w[:, :3, :3] @ self._lidar_origin + w[:, :3, 3])
        dirs = np.ascontiguousarray(
            np.einsum("cij,cbj->cbi", w[:, :3, :3], self._lidar_dirs.reshape(c, b, 3)).reshape(n, 3)
        )
        s = self.scene
        no_boom = np.zeros(0)
        t_tun = np.empty(n)
        t_unused = np.empty(n)
        rgb = np.empty((n, 3), np.float32)
        rgb2 = np.empty((n, 3), np.float32)
        refl_tun = np.empty(n, np.float32)
        refl2 = np.empty(n, np.float32)
        for k in range(c):
            sl = slice(k * b, (k + 1) * b)
            cast_static_serial(
                origins[k], dirs[sl], s.tun, s.rough_a, s.rough_w, s.rough_p, no_boom, s.lights, s.shading,
                t_tun[sl], rgb[sl], refl_tun[sl], t_unused[sl], rgb2[sl], refl2[sl],
            )  # fmt: skip
        use_boom = self._lidar_t_boom < t_tun
        t_static = np.where(use_boom, self._lidar_t_boom, t_tun)
        refl_static = np.where(use_boom, self._lidar_refl_boom, refl_tun).astype(np.float64)
        if not self.paths:
            return t_static, refl_static
        # movers into the rig frame of each column's time (distances along a ray do not depend on the frame)
        rows = self.mover_rows(col_times).copy()
        rfw = np.linalg.inv(w)
        rows[:, :, 1:4] = np.einsum("cij,cmj->cmi", rfw[:, :3, :3], rows[:, :, 1:4]) + rfw[:, None, :3, 3]
        yaw = np.arctan2(w[:, 1, 0], w[:, 0, 0])[:, None]
        heading = np.arctan2(rows[:, :, 5], rows[:, :, 4]) - yaw
        rows[:, :, 4], rows[:, :, 5] = np.cos(heading), np.sin(heading)
        out_t = np.empty(n)
        out_refl = np.empty(n)
        lidar_movers(
            self._lidar_origin, self._lidar_dirs, b, np.ascontiguousarray(rows), t_static, refl_static,
            s.lights, s.shading, out_t, out_refl,
        )  # fmt: skip
        return out_t, out_refl

    def _scan(self, seq: int, truth: bool) -> Scan:
        lm = self._lidar()
        ranges, refl, times = self.lidar_ranges(seq)
        if truth:
            keep = np.isfinite(ranges) & (ranges <= lm.cfg.max_range_m)
            pts = (lm.directions_in_lidar[keep] * ranges[keep, None]).astype(np.float32)
        else:
            _, keep, pts_all = lm.measure(seq, ranges, times)
            pts = pts_all[keep]
        return Scan(
            pts,
            lm.cfg.name,
            lm.scan_start_ns(seq),
            int(seq),
            intensity=refl[keep].astype(np.float32),
            time_ns=times[keep],
            beam=lm.beam[keep],
            column=lm.column[keep],
        )

    def lidar_scan(self, seq: int) -> Scan:
        """Scan ``seq`` as the lidar measures it: range noise, static oscillation, drop-outs; rolling in time."""
        return self._scan(seq, truth=False)

    def lidar_truth(self, seq: int) -> Scan:
        """Scan ``seq`` with exact ranges: no noise, no oscillation, no drop-outs (same times and indices)."""
        return self._scan(seq, truth=True)

    def scan_time_ns(self, seq: int) -> int:
        return self._lidar().scan_start_ns(seq)

    # -- set-up -------------------------------------------------------------------------------------------------
    def warm_up(self) -> None:
        """Run every kernel once (numba compiles them or loads them from its cache)."""
        for name in self._camera_layers:
            self.ground_truth(name, 0)
            break
        if self.lidar_model is not None:
            self.lidar_scan(0)
        tiny = np.zeros((1, 3))
        tiny[0, 0] = 1.0
        origin = (
            self.rig.camera(self.cfg.cameras[0].name).centre_in_world
            if self.cfg.cameras
            else np.array([0.0, 0, 1])
        )
        self._cast_static(origin, tiny, parallel=False)
