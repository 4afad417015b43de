"""Design answers: what sync accuracy a rig needs, and which convergence (and baseline) a pair should have.

- :func:`required_sync`: the largest sync error Δt (seconds) that keeps a camera pair's mean Δd (eq. 5.2), or a
  high percentile of its Δd, at or under a limit, for objects up to a given speed. Δd grows with Δt (Paper II),
  so the answer is found by bracketing and bisection on Δt; each step uses the sampling estimator with the same
  seed (common random numbers: the drawn pairs are the same at every Δt, so the statistic is smooth in Δt).
- :func:`design_rig`: that answer for every camera pair of a rig.
- :func:`optimise_convergence` (past the thesis): over a grid of convergence angles (and baselines), the pair
  with the least mean Δd among those whose views still overlap by a required share at a working depth.
- :func:`converged_pair`: two copies of a camera ``baseline_m`` apart along x, camera 1 (left) turned φ/2 toward
  camera 2 and camera 2 turned -φ/2 (Paper II's arrangement).
"""

from __future__ import annotations

import math
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field, replace

import numpy as np

from teleview.geometry import CameraModel, as_transform, rotation_y
from teleview.rig import CameraSpec, Rig

from .pair import mean_depth_uncertainty, sample_depth_uncertainty
from .rig_matrix import rig_cameras
from .uncertainty import check_speed

__all__ = [
    "SyncRequirement",
    "ConvergenceDesign",
    "converged_pair",
    "pinhole_camera",
    "view_overlap",
    "required_sync",
    "design_rig",
    "optimise_convergence",
]


def pinhole_camera(name: str, width: int, height: int, hfov_deg: float) -> CameraModel:
    """A distortion-free camera with the principal point at the image centre and square pixels."""
    if not 0 < hfov_deg < 180:
        raise ValueError(f"hfov_deg must be in (0, 180), got {hfov_deg}")
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    k = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1.0]])
    return CameraModel(name, width, height, k)


def converged_pair(
    camera: CameraModel, baseline_m: float, convergence_deg: float
) -> tuple[CameraModel, CameraModel]:
    """Cameras at x = -b/2 and +b/2 (camera frame of the rig: x right, y down, z forward), toed in by φ/2 each."""
    if not baseline_m > 0:
        raise ValueError(f"baseline_m must be > 0, got {baseline_m}")
    half = math.radians(convergence_deg) / 2
    a = replace(
        camera,
        name=f"{camera.name}_1",
        world_from_camera=as_transform(rotation_y(half), [-baseline_m / 2, 0, 0]),
    )
    b = replace(
        camera,
        name=f"{camera.name}_2",
        world_from_camera=as_transform(rotation_y(-half), [baseline_m / 2, 0, 0]),
    )
    return a, b


def view_overlap(camera_a: CameraModel, camera_b: CameraModel, depth_m: float, step_px: int = 4) -> float:
    """Share of A's pixels whose scene point at ``depth_m`` (along A's z) B also sees (0..1)."""
    pix = camera_a.pixel_grid()
    grid = pix[(pix[:, 0] % step_px == 0) & (pix[:, 1] % step_px == 0)]
    pts = camera_a.unproject(grid, np.full(len(grid), float(depth_m)))
    uv, z = camera_b.project(pts)
    return float(np.mean(camera_b.in_image(uv) & (z > 0)))


@dataclass(frozen=True)
class SyncRequirement:
    """The largest sync error that keeps the statistic at or under the limit (``bounded=False``: even the
    search's largest Δt does)."""

    camera_a: str
    camera_b: str
    statistic: str
    limit_m: float
    speed_m_s: float
    max_sync_error_s: float
    value_m: float
    mean_m: float
    ci_m: tuple[float, float]
    bounded: bool
    evaluations: int

    def as_dict(self) -> dict:
        return {
            "camera_a": self.camera_a,
            "camera_b": self.camera_b,
            "statistic": self.statistic,
            "limit_m": self.limit_m,
            "speed_m_s": self.speed_m_s,
            "max_sync_error_ms": self.max_sync_error_s * 1e3,
            "value_m": self.value_m,
            "mean_m": self.mean_m,
            "mean_ci_m": list(self.ci_m),
            "bounded": self.bounded,
            "evaluations": self.evaluations,
        }


def required_sync(
    camera_a: CameraModel | CameraSpec,
    camera_b: CameraModel | CameraSpec,
    speed_m_s: float,
    max_uncertainty_m: float,
    *,
    percentile: float | None = None,
    depth_range_m: tuple[float, float] | None = None,
    rolling_shutter: bool = True,
    max_sync_error_s: float = 0.1,
    rel_tol: float = 0.005,
    samples: int = 20000,
    seed: int = 0,
    on_step: Callable[[int, float], None] | None = None,
) -> SyncRequirement:
    """Largest Δt (s) with mean Δd (or its ``percentile``, 0-100) <= ``max_uncertainty_m`` at ``speed_m_s``.

    The pixel pairs are drawn from each camera's own pixel grid (the rig's resolution), so the answer is for the
    rig as it is, up to the sampling error its interval states. ``on_step(evaluations, sync_error_s)`` is called
    after each sample (progress: a rig's pair can take minutes when few pairs count)."""
    check_speed(speed_m_s)
    if not max_uncertainty_m > 0:
        raise ValueError(f"max_uncertainty_m must be > 0 metres, got {max_uncertainty_m}")
    if percentile is not None and not 0 < percentile < 100:
        raise ValueError(f"percentile must be in (0, 100), got {percentile}")
    sa = camera_a if isinstance(camera_a, CameraSpec) else CameraSpec(camera_a)
    sb = camera_b if isinstance(camera_b, CameraSpec) else CameraSpec(camera_b)
    lt = {
        "line_time_a_s": sa.line_time_ns * 1e-9 if rolling_shutter else 0.0,
        "line_time_b_s": sb.line_time_ns * 1e-9 if rolling_shutter else 0.0,
    }
    statistic = "mean" if percentile is None else f"p{percentile:g}"
    if lt["line_time_a_s"] == 0 and lt["line_time_b_s"] == 0:
        return _required_sync_nested(
            sa, sb, speed_m_s, max_uncertainty_m, statistic, percentile, depth_range_m, max_sync_error_s,
            rel_tol, samples, seed, on_step,
        )  # fmt: skip
    return _required_sync_bisect(
        sa, sb, speed_m_s, max_uncertainty_m, statistic, percentile, depth_range_m, lt, max_sync_error_s,
        rel_tol, samples, seed, on_step,
    )  # fmt: skip


def _required_sync_nested(
    sa, sb, v, limit, statistic, percentile, depth_range_m, max_dt, rel_tol, samples, seed, on_step=None
):
    """Global shutter: the pairs that count at a reach s are nested in s, so one sample of pairs at a reach
    above the answer (with each pair's |m|² and sin²θ) gives the statistic at every smaller reach. Resample
    just above the answer until the answer sits in the upper part of the sampled range."""
    from . import _kernels
    from .pair import _plain_rays

    zmin, zmax = (-math.inf, math.inf) if depth_range_m is None else tuple(map(float, depth_range_m))
    oa, da, ka, _ = _plain_rays(sa.model, 0.0)
    ob, db, kb, _ = _plain_rays(sb.model, 0.0)
    w = ob - oa
    seeds = np.random.SeedSequence(seed).generate_state(8)

    def values(s, m2, sin2):
        ok = m2 < s * s
        return 2.0 * np.sqrt(s * s - m2[ok]) / np.sqrt(sin2[ok])

    def stat(vals):
        if len(vals) == 0:
            return 0.0
        return float(np.mean(vals)) if percentile is None else float(np.percentile(vals, percentile))

    s_top = v * max_dt
    evals = 0
    s_hi = s_top
    answer, bounded = None, True
    for stage in range(8):
        m2, sin2, _ = _kernels.sample_pair_geometry(
            da, ka, db, kb, w, s_hi, zmin, zmax, int(samples), 200_000_000, int(seeds[stage])
        )
        evals += 1
        if on_step is not None:
            on_step(evals, s_hi / v if v > 0 else 0.0)
        if stat(values(s_hi, m2, sin2)) <= limit:
            if s_hi >= s_top:
                answer, bounded = s_top, False
                break
            s_hi = min(s_top, s_hi * 1.5)
            continue
        lo, hi = 0.0, s_hi
        while hi - lo > 0.1 * rel_tol * hi:
            mid = 0.5 * (lo + hi)
            if stat(values(mid, m2, sin2)) <= limit:
                lo = mid
            else:
                hi = mid
        answer, bounded = lo, True
        if lo >= s_hi / 1.3 or lo == 0.0:
            break
        s_hi = min(s_top, lo * 1.2)
    if answer is None:
        answer = s_hi
    vals = values(answer, m2, sin2)
    mean = float(np.mean(vals)) if len(vals) else 0.0
    half = 1.96 * float(np.std(vals, ddof=1)) / math.sqrt(len(vals)) if len(vals) > 1 else math.inf
    return SyncRequirement(
        sa.name, sb.name, statistic, limit, v, answer / v, stat(vals), mean, (mean - half, mean + half),
        bounded, evals,
    )  # fmt: skip


def _required_sync_bisect(
    sa, sb, v, limit, statistic, percentile, depth_range_m, lt, max_dt, rel_tol, samples, seed, on_step=None
):
    """Rolling shutter: the reach differs per row pair, so every step resamples (same seed)."""
    evals = 0
    cache = {}

    def stat(dt: float):
        nonlocal evals
        if dt not in cache:
            evals += 1
            r = sample_depth_uncertainty(
                sa.model, sb.model, v, dt, depth_range_m=depth_range_m, samples=samples, seed=seed, **lt
            )
            value = r.mean_m if percentile is None else r.percentile_m(percentile)
            cache[dt] = (value, r)
            if on_step is not None:
                on_step(evals, dt)
        return cache[dt]

    def result(dt, bounded):
        value, r = stat(dt)
        return SyncRequirement(
            sa.name,
            sb.name,
            statistic,
            limit,
            v,
            dt,
            value,
            r.mean_m,
            (r.ci_low_m, r.ci_high_m),
            bounded,
            evals,
        )

    if stat(max_dt)[0] <= limit:
        return result(max_dt, False)
    lo, hi = 0.0, max_dt
    while hi - lo > rel_tol * hi:
        mid = 0.5 * (lo + hi)
        if stat(mid)[0] <= limit:
            lo = mid
        else:
            hi = mid
    return result(lo if lo > 0 else hi, True)


def design_rig(
    rig: Rig | Sequence[CameraModel | CameraSpec],
    speed_m_s: float,
    max_uncertainty_m: float,
    *,
    on_pair: Callable[[str, str], None] | None = None,
    **options,
) -> list[SyncRequirement]:
    """:func:`required_sync` for every camera pair of the rig (at least two cameras)."""
    specs = rig_cameras(rig)
    out = []
    for i in range(len(specs)):
        for j in range(i + 1, len(specs)):
            out.append(required_sync(specs[i], specs[j], speed_m_s, max_uncertainty_m, **options))
            if on_pair is not None:
                on_pair(specs[i].name, specs[j].name)
    return out


@dataclass(frozen=True)
class ConvergenceDesign:
    """The best (least mean Δd) arrangement meeting the overlap, and every arrangement tried."""

    convergence_deg: float
    baseline_m: float
    mean_m: float
    overlap: float
    table: list[dict] = field(repr=False)


def optimise_convergence(
    camera: CameraModel,
    *,
    speed_m_s: float,
    sync_error_s: float,
    min_overlap: float,
    overlap_depth_m: float,
    baselines_m: Sequence[float] = (0.5,),
    convergence_deg: Sequence[float] = tuple(np.arange(0.0, 40.01, 2.5)),
    depth_range_m: tuple[float, float] | None = None,
    exact: bool = True,
) -> ConvergenceDesign:
    """Minimise mean Δd over convergence (and baseline) subject to ``view_overlap >= min_overlap``.

    Every candidate is evaluated (a grid: mean Δd is smooth in φ, and the grid is the figure a designer wants);
    ``exact=False`` uses the sampling estimator (fixed seed) for large cameras.
    """
    if not 0 <= min_overlap <= 1:
        raise ValueError(f"min_overlap must be in [0, 1], got {min_overlap}")
    table = []
    for b in baselines_m:
        for phi in convergence_deg:
            ca, cb = converged_pair(camera, float(b), float(phi))
            overlap = view_overlap(ca, cb, overlap_depth_m)
            if exact:
                mean = mean_depth_uncertainty(
                    ca, cb, speed_m_s, sync_error_s, depth_range_m=depth_range_m
                ).mean_m
            else:
                mean = sample_depth_uncertainty(
                    ca, cb, speed_m_s, sync_error_s, depth_range_m=depth_range_m, samples=20000
                ).mean_m
            table.append(
                {
                    "baseline_m": float(b),
                    "convergence_deg": float(phi),
                    "overlap": overlap,
                    "mean_uncertainty_m": mean,
                }
            )
    ok = [r for r in table if r["overlap"] >= min_overlap and r["mean_uncertainty_m"] > 0]
    if not ok:
        best_overlap = max(r["overlap"] for r in table)
        raise ValueError(
            f"no arrangement reaches overlap {min_overlap:.2f} at {overlap_depth_m} m (best {best_overlap:.2f}); "
            "widen the convergence or baseline grid or lower min_overlap"
        )
    best = min(ok, key=lambda r: r["mean_uncertainty_m"])
    return ConvergenceDesign(
        best["convergence_deg"], best["baseline_m"], best["mean_uncertainty_m"], best["overlap"], table
    )
