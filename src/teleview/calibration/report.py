"""A calibration report: per-camera figures (residuals, where corners were observed, projection uncertainty) and a
Markdown summary with RMS errors and every parameter with its standard deviation."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from .models import param_names
from .uncertainty import uncertainty_map

__all__ = ["coverage_map", "write_report"]


def coverage_map(image_points: list[np.ndarray], size: tuple[int, int], cell_px: int = 40) -> np.ndarray:
    """(rows, cols) count of observed corners per ``cell_px`` cell of the image."""
    w, h = size
    grid = np.zeros((int(np.ceil(h / cell_px)), int(np.ceil(w / cell_px))), dtype=np.int64)
    for p in image_points:
        c = np.clip((p[:, 0] + 0.5) // cell_px, 0, grid.shape[1] - 1).astype(int)
        r = np.clip((p[:, 1] + 0.5) // cell_px, 0, grid.shape[0] - 1).astype(int)
        np.add.at(grid, (r, c), 1)
    return grid


def write_report(calibration, out_dir: str | Path, skipped: list[tuple[str, str]] | None = None) -> Path:
    """Write ``report.md`` and one PNG per camera into ``out_dir``; returns the Markdown path."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    res, prob = calibration.result, calibration.problem
    names = param_names(calibration.model)
    lens = calibration.lens.describe() if getattr(calibration, "lens", None) else calibration.model
    lines = [f"# Calibration report (lens model {lens})", ""]
    lines += [
        f"{len(prob.object_points)} views, {res.n_outliers} corners rejected as outliers, residual sigma {res.sigma_px:.3f} px.",
        "",
    ]
    lines += ["| camera | RMS (px) | " + " | ".join(names) + " |", "|---" * (len(names) + 2) + "|"]
    for gi, cam in enumerate(calibration.camera_names):
        vals = res.intrinsics[gi]
        std = res.intrinsic_std(gi)
        cells = [f"{v:.5g} ± {s:.2g}" for v, s in zip(vals, std, strict=True)]
        lines.append(f"| {cam} | {calibration.rms_px[cam]:.3f} | " + " | ".join(cells) + " |")
    lines.append("")
    for gi, cam in enumerate(calibration.camera_names):
        model = calibration.cameras[cam]
        idx = np.flatnonzero(prob.group == gi)
        pts = [prob.image_points[i] for i in idx]
        r = np.concatenate([res.residuals_px[i][res.inliers[i]] for i in idx])
        cov = coverage_map(pts, model.size)
        umap, _ = uncertainty_map(model, res.intrinsics[gi], res.intrinsic_covariance(gi), calibration.model)
        fig, ax = plt.subplots(1, 3, figsize=(15, 4.2), constrained_layout=True)
        ax[0].scatter(r[:, 0], r[:, 1], s=2, alpha=0.4)
        lim = max(1.0, float(np.abs(r).max()) * 1.05)
        ax[0].set(
            xlim=(-lim, lim),
            ylim=(-lim, lim),
            aspect="equal",
            title=f"{cam}: residuals (px), RMS {calibration.rms_px[cam]:.3f}",
        )
        ext = (-0.5, model.width - 0.5, model.height - 0.5, -0.5)
        im = ax[1].imshow(cov, extent=ext, cmap="viridis")
        ax[1].set_title("corners observed per 40 px cell")
        fig.colorbar(im, ax=ax[1], shrink=0.8)
        im = ax[2].imshow(umap, extent=ext, cmap="magma")
        ax[2].set_title("projection uncertainty (px, worst direction)")
        fig.colorbar(im, ax=ax[2], shrink=0.8)
        png = out / f"{cam}.png"
        fig.savefig(png, dpi=100)
        plt.close(fig)
        lines += [
            f"## {cam}",
            "",
            f"![{cam}]({png.name})",
            "",
            f"Projection uncertainty: median {np.median(umap):.3f} px, worst {umap.max():.3f} px.",
            "",
        ]
    for cam in calibration.camera_names[1:]:
        t = calibration.camera_from_camera(cam, calibration.camera_names[0])
        std = calibration.pose_std(cam)
        lines.append(
            f"- {cam}_from_{calibration.camera_names[0]}: translation {np.round(t[:3, 3], 5).tolist()} m "
            f"(± {np.round(std[3:], 5).tolist()}), |t| = {np.linalg.norm(t[:3, 3]):.5f} m"
        )
    if skipped:
        lines += ["", "## Images skipped", ""] + [f"- {p}: {why}" for p, why in skipped]
    md = out / "report.md"
    md.write_text("\n".join(lines) + "\n")
    return md
