"""Camera models: pinhole with OpenCV distortion, and OpenCV's fisheye model.

Frames and units (docs/conventions.md):
- camera frame x right, y down, z forward (OpenCV); ``world_from_camera`` is a 4x4 float64 transform;
- pixel (0, 0) is the centre of the top-left pixel; pixels are (u, v) = (column, row) in float64;
- depth is metres along the camera z axis;
- distortion coefficients are in OpenCV's order (k1, k2, p1, p2[, k3[, k4, k5, k6[, s1, s2, s3, s4]]]) for the
  pinhole model and (k1, k2, k3, k4) for the fisheye model, so ``cv2.projectPoints`` and
  ``cv2.fisheye.projectPoints`` are the oracles.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from .transforms import invert, transform_directions, transform_points

__all__ = ["CameraModel", "PINHOLE", "FISHEYE"]

PINHOLE = "pinhole"
FISHEYE = "fisheye"
_PINHOLE_DIST_LENGTHS = (0, 4, 5, 8, 12)


def _dist12(dist: np.ndarray) -> np.ndarray:
    d = np.zeros(12)
    d[: dist.size] = dist
    return d


def _distort_pinhole(x: np.ndarray, y: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4 = d
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xy = x * y
    xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy + s3 * r2 + s4 * r4
    return xd, yd


def _undistort_pinhole(xd: np.ndarray, yd: np.ndarray, d: np.ndarray, iterations: int = 30):
    """Invert the OpenCV distortion by Newton's method (finite-difference Jacobian), vectorised."""
    x, y = xd.copy(), yd.copy()
    # a few fixed-point steps (OpenCV's own scheme) to start inside the basin
    for _ in range(5):
        fx, fy = _distort_pinhole(x, y, d)
        x, y = x - (fx - xd), y - (fy - yd)
    h = 1e-7
    for _ in range(iterations):
        fx, fy = _distort_pinhole(x, y, d)
        ex, ey = fx - xd, fy - yd
        if np.nanmax(np.abs(np.concatenate([ex, ey])), initial=0.0) < 1e-15:
            break
        fxx, fyx = _distort_pinhole(x + h, y, d)
        fxy, fyy = _distort_pinhole(x, y + h, d)
        a, b = (fxx - fx) / h, (fxy - fx) / h
        c, e = (fyx - fy) / h, (fyy - fy) / h
        det = a * e - b * c
        det = np.where(np.abs(det) < 1e-12, 1e-12, det)
        x = x - (e * ex - b * ey) / det
        y = y - (-c * ex + a * ey) / det
    return x, y


def _fisheye_theta_d(theta: np.ndarray, d: np.ndarray) -> np.ndarray:
    t2 = theta * theta
    return theta * (1 + t2 * (d[0] + t2 * (d[1] + t2 * (d[2] + t2 * d[3]))))


@dataclass(frozen=True, eq=False)
class CameraModel:
    """A calibrated camera.

    ``K`` is the 3x3 intrinsic matrix in pixels, ``dist`` the distortion coefficients (OpenCV order),
    ``width``/``height`` the image size in pixels and ``world_from_camera`` the pose (4x4, metres).
    """

    name: str
    width: int
    height: int
    K: np.ndarray
    dist: np.ndarray = field(default_factory=lambda: np.zeros(0))
    world_from_camera: np.ndarray = field(default_factory=lambda: np.eye(4))
    model: str = PINHOLE

    def __post_init__(self) -> None:
        k = np.array(self.K, dtype=np.float64)
        if k.shape != (3, 3) or not np.all(np.isfinite(k)):
            raise ValueError(f"camera {self.name!r}: K must be a finite 3x3 matrix, got shape {k.shape}")
        if k[0, 0] <= 0 or k[1, 1] <= 0:
            raise ValueError(
                f"camera {self.name!r}: focal lengths must be positive, got fx={k[0, 0]}, fy={k[1, 1]}"
            )
        d = np.array(self.dist, dtype=np.float64).reshape(-1)
        if self.model == PINHOLE:
            if d.size not in _PINHOLE_DIST_LENGTHS and d.size != 14:
                raise ValueError(
                    f"camera {self.name!r}: pinhole distortion must have 0, 4, 5, 8 or 12 coefficients "
                    f"(OpenCV order k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4), got {d.size}"
                )
            if d.size == 14:
                if np.any(d[12:] != 0):
                    raise ValueError(
                        f"camera {self.name!r}: tilted-sensor coefficients (tauX, tauY) are not supported"
                    )
                d = d[:12]
        elif self.model == FISHEYE:
            if d.size not in (0, 4):
                raise ValueError(
                    f"camera {self.name!r}: fisheye distortion must have 4 coefficients (k1..k4), got {d.size}"
                )
            d = _dist12(d)[:4]
        else:
            raise ValueError(
                f"camera {self.name!r}: model must be 'pinhole' or 'fisheye', got {self.model!r}"
            )
        if not np.all(np.isfinite(d)):
            raise ValueError(f"camera {self.name!r}: distortion coefficients must be finite")
        pose = np.array(self.world_from_camera, dtype=np.float64)
        if pose.shape != (4, 4):
            raise ValueError(f"camera {self.name!r}: world_from_camera must be 4x4, got {pose.shape}")
        if int(self.width) <= 0 or int(self.height) <= 0:
            raise ValueError(
                f"camera {self.name!r}: image size must be positive, got {self.width}x{self.height}"
            )
        for arr in (k, d, pose):
            arr.setflags(write=False)
        object.__setattr__(self, "K", k)
        object.__setattr__(self, "dist", d)
        object.__setattr__(self, "world_from_camera", pose)
        object.__setattr__(self, "width", int(self.width))
        object.__setattr__(self, "height", int(self.height))

    # -- convenient views -------------------------------------------------------------------------------------
    @property
    def fx(self) -> float:
        return float(self.K[0, 0])

    @property
    def fy(self) -> float:
        return float(self.K[1, 1])

    @property
    def cx(self) -> float:
        return float(self.K[0, 2])

    @property
    def cy(self) -> float:
        return float(self.K[1, 2])

    @property
    def size(self) -> tuple[int, int]:
        """(width, height) in pixels, as OpenCV takes image sizes."""
        return self.width, self.height

    @property
    def camera_from_world(self) -> np.ndarray:
        return invert(self.world_from_camera)

    @property
    def centre_in_world(self) -> np.ndarray:
        return self.world_from_camera[:3, 3].copy()

    @property
    def has_distortion(self) -> bool:
        return bool(np.any(self.dist != 0))

    def with_pose(self, world_from_camera: np.ndarray) -> CameraModel:
        return replace(self, world_from_camera=world_from_camera)

    def scaled(self, factor: float) -> CameraModel:
        """The same camera at ``factor`` times the resolution (pixel-centre convention kept)."""
        k = self.K.copy()
        k[:2, :2] *= factor
        k[:2, 2] = (k[:2, 2] + 0.5) * factor - 0.5
        return replace(self, K=k, width=round(self.width * factor), height=round(self.height * factor))

    # -- normalised image plane -------------------------------------------------------------------------------
    def distort_normalised(self, xy: np.ndarray) -> np.ndarray:
        """Ideal normalised coordinates (X/Z, Y/Z), shape (N, 2), to distorted normalised coordinates."""
        xy = np.asarray(xy, dtype=np.float64)
        x, y = xy[..., 0], xy[..., 1]
        if self.model == FISHEYE:
            r = np.hypot(x, y)
            theta = np.arctan(r)
            scale = np.where(r > 1e-12, _fisheye_theta_d(theta, self.dist) / np.maximum(r, 1e-300), 1.0)
            return np.stack([x * scale, y * scale], axis=-1)
        if not self.has_distortion:
            return xy.copy()
        xd, yd = _distort_pinhole(x, y, _dist12(self.dist))
        return np.stack([xd, yd], axis=-1)

    def undistort_normalised(self, xy_distorted: np.ndarray) -> np.ndarray:
        """Inverse of :meth:`distort_normalised` (Newton, converged to ~1e-15)."""
        xyd = np.asarray(xy_distorted, dtype=np.float64)
        xd, yd = xyd[..., 0].ravel(), xyd[..., 1].ravel()
        if self.model == FISHEYE:
            theta_d = np.hypot(xd, yd)
            theta = theta_d.copy()
            for _ in range(30):
                t2 = theta * theta
                d = self.dist
                f = _fisheye_theta_d(theta, d) - theta_d
                df = 1 + t2 * (3 * d[0] + t2 * (5 * d[1] + t2 * (7 * d[2] + t2 * 9 * d[3])))
                theta = theta - f / df
                if np.max(np.abs(f), initial=0.0) < 1e-15:
                    break
            scale = np.where(theta_d > 1e-12, np.tan(theta) / np.maximum(theta_d, 1e-300), 1.0)
            x, y = xd * scale, yd * scale
        elif not self.has_distortion:
            x, y = xd, yd
        else:
            x, y = _undistort_pinhole(xd, yd, _dist12(self.dist))
        return np.stack([x, y], axis=-1).reshape(xyd.shape)

    def pixels_from_normalised(self, xy_distorted: np.ndarray) -> np.ndarray:
        xy = np.asarray(xy_distorted, dtype=np.float64)
        k = self.K
        u = k[0, 0] * xy[..., 0] + k[0, 1] * xy[..., 1] + k[0, 2]
        v = k[1, 1] * xy[..., 1] + k[1, 2]
        return np.stack([u, v], axis=-1)

    def normalised_from_pixels(self, pixels: np.ndarray) -> np.ndarray:
        uv = np.asarray(pixels, dtype=np.float64)
        k = self.K
        y = (uv[..., 1] - k[1, 2]) / k[1, 1]
        x = (uv[..., 0] - k[0, 2] - k[0, 1] * y) / k[0, 0]
        return np.stack([x, y], axis=-1)

    # -- the three operations everything uses -----------------------------------------------------------------
    def project_camera_points(self, points_in_camera: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) points in the camera frame; returns (pixels (N, 2), depth_m (N,)).

        Points with depth <= 0 (behind the camera) get NaN pixels.
        """
        p = np.asarray(points_in_camera, dtype=np.float64).reshape(-1, 3)
        z = p[:, 2]
        with np.errstate(divide="ignore", invalid="ignore"):
            xy = p[:, :2] / z[:, None]
        xy[z <= 0] = np.nan
        return self.pixels_from_normalised(self.distort_normalised(xy)), z.copy()

    def project(self, points_in_world: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Project (N, 3) world points (metres); returns (pixels (N, 2), depth_m along camera z (N,))."""
        return self.project_camera_points(transform_points(self.camera_from_world, points_in_world))

    def unproject(self, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        """Pixels (N, 2) and depth along camera z (N,) metres to (N, 3) points in the world frame."""
        return transform_points(self.world_from_camera, self.unproject_to_camera(pixels, depth_m))

    def unproject_to_camera(self, pixels: np.ndarray, depth_m: np.ndarray) -> np.ndarray:
        uv = np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        z = np.asarray(depth_m, dtype=np.float64).reshape(-1)
        if z.size == 1 and uv.shape[0] != 1:
            z = np.full(uv.shape[0], float(z[0]))
        if z.shape[0] != uv.shape[0]:
            raise ValueError(f"unproject: {uv.shape[0]} pixels but {z.shape[0]} depths")
        xy = self.undistort_normalised(self.normalised_from_pixels(uv))
        return np.column_stack([xy * z[:, None], z])

    def pixel_grid(self) -> np.ndarray:
        """(H*W, 2) pixel centres (u, v), row-major (row 0 first)."""
        v, u = np.mgrid[0 : self.height, 0 : self.width]
        return np.column_stack([u.ravel(), v.ravel()]).astype(np.float64)

    def rays(self, pixels: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """Rays through pixels in the world frame: (origins (N, 3), unit directions (N, 3)).

        Without ``pixels``, every pixel centre of the image in row-major order.
        """
        uv = self.pixel_grid() if pixels is None else np.asarray(pixels, dtype=np.float64).reshape(-1, 2)
        xy = self.undistort_normalised(self.normalised_from_pixels(uv))
        d_cam = np.column_stack([xy, np.ones(len(xy))])
        d_cam /= np.linalg.norm(d_cam, axis=1, keepdims=True)
        d_world = transform_directions(self.world_from_camera, d_cam)
        origins = np.broadcast_to(self.centre_in_world, d_world.shape).copy()
        return origins, d_world

    def in_image(self, pixels: np.ndarray, margin_px: float = 0.0) -> np.ndarray:
        """True where a pixel lies inside the image (pixel-centre convention: -0.5 .. W-0.5)."""
        uv = np.asarray(pixels, dtype=np.float64)
        with np.errstate(invalid="ignore"):
            return (
                (uv[..., 0] >= -0.5 + margin_px)
                & (uv[..., 0] < self.width - 0.5 - margin_px)
                & (uv[..., 1] >= -0.5 + margin_px)
                & (uv[..., 1] < self.height - 0.5 - margin_px)
            )

    def __repr__(self) -> str:
        return (
            f"CameraModel({self.name!r}, {self.width}x{self.height}, fx={self.fx:.2f}, fy={self.fy:.2f}, "
            f"cx={self.cx:.2f}, cy={self.cy:.2f}, model={self.model}, dist={np.round(self.dist, 6).tolist()})"
        )
