"""The thesis's identity-constraint assessment (Paper I) on the simulated dolly, as one call: target-based
calibration (every view alone, and rig-constrained) against targetless calibration (structure from motion),
each scored against the dolly's identity constraints and its exact cameras.

    results = assess_dolly(DollyConfig(noise_px=0.2), lens, progress=print)   # list of GridAssessment
"""

from __future__ import annotations

import tempfile
import time
from collections.abc import Callable
from pathlib import Path

from .assessment import (
    GridAssessment,
    GridEstimate,
    assess_grid,
    estimate_from_calibration,
    estimate_from_cameras,
)
from .calibrate import CalibrationError, calibrate_rig
from .models import param_names, params_from_camera
from .simulate import DollyConfig, simulate_dolly

__all__ = ["assess_dolly", "steps"]


def steps(target_only: bool) -> int:
    """How many steps :func:`assess_dolly` reports."""
    return 3 if target_only else 5


class _QuietColmap:
    """Hold COLMAP's own log (thousands of lines on stderr) to its warnings while the assessment runs it."""

    def __enter__(self):
        import pycolmap

        self._level = pycolmap.logging.minloglevel
        pycolmap.logging.minloglevel = 1  # warnings and errors only
        return self

    def __exit__(self, *exc):
        import pycolmap

        pycolmap.logging.minloglevel = self._level
        return False


def assess_dolly(
    cfg: DollyConfig,
    lens,
    target_only: bool = False,
    keep: Path | None = None,
    progress: Callable[[str], None] = lambda text: None,
) -> list[GridAssessment]:
    """Simulate the dolly (``cfg``), calibrate its views from the board with lens model ``lens`` (every view as
    its own camera, as the thesis's AMCC, and with the rig constraint) and, unless ``target_only``, from ordinary
    images of a textured scene by structure from motion (pycolmap, scaled by the known dolly travel; its views and
    model kept in ``keep``, else a temporary folder); each scored against the constraints and the exact cameras.
    ``progress`` gets one line per step ('[k/n] what (elapsed s)'). Raises CalibrationError when structure from
    motion registers too few views to score."""
    model = lens.layout
    n = steps(target_only)
    t_start = time.perf_counter()

    def step(k: int, text: str) -> None:
        progress(f"[{k}/{n}] {text} ({time.perf_counter() - t_start:.0f} s)")

    step(
        1,
        f"simulating the dolly: {cfg.n_cameras} cameras x {cfg.n_positions} positions, "
        f"{cfg.n_placements} board placements",
    )
    data = simulate_dolly(cfg)
    truth = GridEstimate(
        "truth",
        param_names(model),
        {
            (c, p): params_from_camera(data.cameras[c], model)
            for c in range(cfg.n_cameras)
            for p in range(cfg.n_positions)
        },
        data.world_from_camera,
    )
    grid = (cfg.n_cameras, cfg.n_positions, cfg.camera_spacing_m, cfg.dolly_step_m)
    results = []
    for k, (rig, label) in enumerate(((False, "every view alone"), (True, "rig-constrained")), start=2):
        step(k, f"target-based calibration, {label} ({lens.describe()})")
        cal = calibrate_rig(data.views(rig), data.image_sizes(rig), model=lens)
        est = estimate_from_calibration(cal, cfg.n_cameras, cfg.n_positions, rig, label)
        results.append(assess_grid(est, *grid, truth))
    if target_only:
        return results
    from .targetless import calibrate_targetless, render_dolly

    with tempfile.TemporaryDirectory(prefix="teleview-assess-") as tmp:
        folder = Path(tmp) if keep is None else keep
        n_views = cfg.n_cameras * cfg.n_positions
        step(4, f"targetless calibration: rendering the {n_views} views of a textured scene")
        paths = render_dolly(data, folder / "images")
        step(5, f"targetless calibration: structure from motion on the {n_views} views (pycolmap)")
        travel = (cfg.n_positions - 1) * cfg.dolly_step_m
        with _QuietColmap():
            res = calibrate_targetless(
                paths, folder / "colmap", ("cam0@pos0", f"cam0@pos{cfg.n_positions - 1}", travel)
            )
    progress(
        f"targetless: {len(res.cameras)} of {len(paths)} views registered, "
        f"reprojection {res.mean_reprojection_error_px:.3f} px"
    )
    try:
        est = estimate_from_cameras(res.cameras, cfg.n_cameras, cfg.n_positions, "targetless (SfM)", model)
    except ValueError as exc:  # too few views registered to score the grid
        raise CalibrationError(f"targetless calibration: {exc}") from None
    results.append(assess_grid(est, *grid, truth))
    return results
