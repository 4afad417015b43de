"""Lens models the calibration solves for, as flat intrinsic parameter vectors, and a vectorised projection.

Parameter vector per camera: ``fx, fy, cx, cy`` (pixels) then the distortion coefficients in OpenCV's order. Models:

- ``pinhole4``: k1 k2 p1 p2 (k3 held at 0; Bouguet's toolbox default)
- ``pinhole5``: k1 k2 p1 p2 k3 (OpenCV's default)
- ``rational8``: k1 k2 p1 p2 k3 k4 k5 k6 (OpenCV's CALIB_RATIONAL_MODEL)
- ``fisheye``: k1 k2 k3 k4 (OpenCV's fisheye / Kannala-Brandt model)

``cv2.projectPoints`` / ``cv2.fisheye.projectPoints`` are the oracles for :func:`project_normalised`.

A :class:`LensModel` is what a calibration solves for: one of these parameter layouts, the parameters it leaves
free, and the values it holds the others at (OpenCV's ``CALIB_FIX_K1`` .. ``CALIB_FIX_K6``,
``CALIB_ZERO_TANGENT_DIST``, ``CALIB_FIX_TANGENT_DIST``, ``CALIB_FIX_PRINCIPAL_POINT``, ``CALIB_FIX_FOCAL_LENGTH``
with ``CALIB_USE_INTRINSIC_GUESS`` for a given value; mrcal's lens models choose their coefficients the same way).
Named lens models (:data:`LENS_MODELS`):

- ``k1k2``: k1 k2 (Zhang's model; p1 p2 k3 held at 0), as OpenCV's ``CALIB_ZERO_TANGENT_DIST | CALIB_FIX_K3``
- ``k1k2k3``: k1 k2 k3 (radial only; ``CALIB_ZERO_TANGENT_DIST``)
- ``pinhole4``: k1 k2 p1 p2 (``CALIB_FIX_K3``; Bouguet's toolbox default)
- ``pinhole5``: k1 k2 p1 p2 k3 (OpenCV's default)
- ``rational8``: k1 .. k6 and p1 p2 (``CALIB_RATIONAL_MODEL``)
- ``fisheye``: k1 .. k4 of ``cv2.fisheye``
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from teleview.geometry import FISHEYE, PINHOLE, CameraModel

__all__ = [
    "LENS_MODELS",
    "LensModel",
    "lens_model",
    "MODELS",
    "param_names",
    "n_params",
    "camera_from_params",
    "params_from_camera",
    "project_camera_frame",
]

MODELS = {
    "pinhole4": ("k1", "k2", "p1", "p2"),
    "pinhole5": ("k1", "k2", "p1", "p2", "k3"),
    "rational8": ("k1", "k2", "p1", "p2", "k3", "k4", "k5", "k6"),
    "fisheye": ("k1", "k2", "k3", "k4"),
}


#: named lens models: (parameter layout, the distortion coefficients left free); the layout's other coefficients
#: are held at 0 unless fixed to another value
LENS_MODELS: dict[str, tuple[str, tuple[str, ...]]] = {
    "k1k2": ("pinhole4", ("k1", "k2")),
    "k1k2k3": ("pinhole5", ("k1", "k2", "k3")),
    "pinhole4": ("pinhole4", MODELS["pinhole4"]),
    "pinhole5": ("pinhole5", MODELS["pinhole5"]),
    "rational8": ("rational8", MODELS["rational8"]),
    "fisheye": ("fisheye", MODELS["fisheye"]),
}
#: other names accepted for the named lens models
LENS_MODEL_ALIASES = {
    "zhang": "k1k2",
    "k1k2p1p2": "pinhole4",
    "k1k2p1p2k3": "pinhole5",
    "rational": "rational8",
}
#: pinhole layouts, smallest first: fixing a coefficient a layout lacks moves to the next that has it
_PINHOLE_LAYOUTS = ("pinhole4", "pinhole5", "rational8")


@dataclass(frozen=True)
class LensModel:
    """What a calibration solves for: the parameter ``layout`` (a key of :data:`MODELS`), the ``free`` parameter
    names (of ``param_names(layout)``) and ``held``, the value of every other parameter (distortion coefficients
    default to 0; a held fx, fy, cx or cy needs a value). ``name`` is the named model it started from."""

    name: str
    layout: str
    free: tuple[str, ...]
    held: tuple[tuple[str, float], ...] = ()

    @property
    def names(self) -> tuple[str, ...]:
        return param_names(self.layout)

    def free_mask(self) -> np.ndarray:
        """(P,) bool over ``param_names(layout)``: True where the parameter is solved for."""
        return np.array([n in self.free for n in self.names])

    def held_values(self) -> dict[str, float]:
        """Every held parameter and its value."""
        return dict(self.held)

    def apply_held(self, params: np.ndarray) -> np.ndarray:
        """``params`` (P,) with the held parameters set to their values."""
        out = np.array(params, dtype=np.float64)
        for n, v in self.held:
            out[self.names.index(n)] = v
        return out

    def describe(self) -> str:
        """One line: the model's name, the free coefficients and the held ones, e.g.
        ``k1k2 (free k1 k2; held p1 = 0, p2 = 0, k3 = 0)``."""
        held = [f"{n} = {v:g}" for n, v in self.held]
        if self.layout == "pinhole4":
            held.append("k3 = 0")
        free = [n for n in self.free if n not in ("fx", "fy", "cx", "cy")]
        text = f"{self.name} (free {' '.join(free) or 'no distortion'}"
        return text + (f"; held {', '.join(held)})" if held else ")")


def lens_model(model: str | LensModel = "pinhole5", fix: Mapping[str, float] | None = None) -> LensModel:
    """The :class:`LensModel` of a named model (:data:`LENS_MODELS` or an alias) with the parameters in ``fix``
    held at the given values: any distortion coefficient of OpenCV's order (k1 k2 p1 p2 k3 k4 k5 k6, or the
    fisheye k1 .. k4) and fx, fy, cx, cy. Fixing a pinhole coefficient the named model lacks (k3 of ``k1k2``, k4 of
    ``pinhole5``) holds it at that value in the next larger layout. Raises ValueError on an unknown name or a
    value that is not finite."""
    if isinstance(model, LensModel):
        base = model
    else:
        key = LENS_MODEL_ALIASES.get(str(model), str(model))
        if key not in LENS_MODELS:
            names = sorted(LENS_MODELS) + sorted(LENS_MODEL_ALIASES)
            raise ValueError(f"lens model must be one of {', '.join(names)}, got {model!r}")
        layout, free_dist = LENS_MODELS[key]
        free = ("fx", "fy", "cx", "cy") + free_dist
        held = tuple((n, 0.0) for n in MODELS[layout] if n not in free_dist)
        base = LensModel(key, layout, free, held)
    if not fix:
        return base
    layout, free, held = base.layout, list(base.free), dict(base.held)
    for n, v in fix.items():
        try:
            value = float(v)
        except (TypeError, ValueError):
            raise ValueError(f"fixed {n}: expected a number, got {v!r}") from None
        if not np.isfinite(value):
            raise ValueError(f"fixed {n}: expected a finite number, got {v!r}")
        if n not in param_names(layout):
            bigger = [m for m in _PINHOLE_LAYOUTS if n in param_names(m)]
            if layout not in _PINHOLE_LAYOUTS or not bigger:
                raise ValueError(
                    f"fixed {n}: not a parameter of the {base.name} lens model "
                    f"(its parameters: {' '.join(param_names(layout))})"
                )
            # the next larger layout (they are nested): its extra coefficients are held at 0 unless fixed
            old, layout = layout, bigger[0]
            for extra in param_names(layout):
                if extra not in param_names(old):
                    held.setdefault(extra, 0.0)
        held[n] = value
        if n in free:
            free.remove(n)
    order = param_names(layout)
    return LensModel(
        base.name,
        layout,
        tuple(n for n in order if n in free),
        tuple((n, held[n]) for n in order if n in held),
    )


def check_model(model: str) -> str:
    if model not in MODELS:
        raise ValueError(f"lens model must be one of {sorted(MODELS)}, got {model!r}")
    return model


def param_names(model: str) -> tuple[str, ...]:
    return ("fx", "fy", "cx", "cy") + MODELS[check_model(model)]


def n_params(model: str) -> int:
    return 4 + len(MODELS[check_model(model)])


def camera_from_params(
    params: np.ndarray, model: str, size: tuple[int, int], name: str, world_from_camera=None
):
    """A :class:`CameraModel` from an intrinsic parameter vector."""
    p = np.asarray(params, dtype=np.float64)
    k = np.array([[p[0], 0, p[2]], [0, p[1], p[3]], [0, 0, 1.0]])
    d = p[4:]
    if model == "pinhole4":
        d = np.concatenate([d, [0.0]])
    pose = np.eye(4) if world_from_camera is None else world_from_camera
    return CameraModel(name, size[0], size[1], k, d, pose, FISHEYE if model == "fisheye" else PINHOLE)


def params_from_camera(camera: CameraModel, model: str) -> np.ndarray:
    """The parameter vector of ``camera`` in ``model`` (coefficients it lacks are 0)."""
    d = np.zeros(len(MODELS[check_model(model)]))
    n = min(d.size, camera.dist.size)
    d[:n] = camera.dist[:n]
    return np.concatenate([[camera.fx, camera.fy, camera.cx, camera.cy], d])


def project_camera_frame(points_in_camera: np.ndarray, params: np.ndarray, model: str) -> np.ndarray:
    """Project (N, 3) camera-frame points with per-point intrinsics ``params`` ((N, P) or (P,)); (N, 2) pixels."""
    p = np.asarray(points_in_camera, dtype=np.float64)
    q = np.asarray(params, dtype=np.float64)
    if q.ndim == 1:
        q = np.broadcast_to(q, (p.shape[0], q.size))
    z = p[:, 2]
    x, y = p[:, 0] / z, p[:, 1] / z
    if model == "fisheye":
        r = np.sqrt(x * x + y * y)
        th = np.arctan(r)
        t2 = th * th
        thd = th * (1 + t2 * (q[:, 4] + t2 * (q[:, 5] + t2 * (q[:, 6] + t2 * q[:, 7]))))
        s = np.where(r > 1e-12, thd / np.maximum(r, 1e-300), 1.0)
        xd, yd = x * s, y * s
    else:
        r2 = x * x + y * y
        k1, k2, p1, p2 = q[:, 4], q[:, 5], q[:, 6], q[:, 7]
        radial = 1 + r2 * (k1 + r2 * k2)
        if model in ("pinhole5", "rational8"):
            radial = radial + q[:, 8] * r2 * r2 * r2
        if model == "rational8":
            radial = radial / (1 + r2 * (q[:, 9] + r2 * (q[:, 10] + r2 * q[:, 11])))
        xy = x * y
        xd = x * radial + 2 * p1 * xy + p2 * (r2 + 2 * x * x)
        yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * xy
    return np.column_stack([q[:, 0] * xd + q[:, 2], q[:, 1] * yd + q[:, 3]])
