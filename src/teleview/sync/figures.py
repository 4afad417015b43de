"""Paper II's experiments, reproduced: tables (CSV) and plots (PNG and SVG, matplotlib Agg).

The two-camera system (``FigureSetup``, docs/sync.md): two identical distortion-free cameras, 60° horizontal
field of view, 4:3, 0.5 m apart along x, depth range 0.5 to 20 m along each camera's z axis; resolution
160x120 by default (eq. 5.2 is a mean over pixel pairs, so it changes little with resolution; the benchmark
runs 640x480). The experiments:

1. ``dd_vs_dt``: mean Δd against Δt = 0 to 25 ms for v = 0.7, 1.4, 2.1, 2.8 m/s, parallel (φ = 0) and
   converged (φ = 20°) pairs;
2. ``dd_vs_convergence``: mean Δd against φ = 0 to 40° (camera 1 turned φ/2, camera 2 -φ/2), Δt = 25 ms;
3. ``principal_vs_all``: all ray pairs against only camera 1's principal ray, against Δt at v = 2.8 m/s,
   and the distributions of Δd of both at Δt = 25 ms.

All means are exact (:func:`teleview.sync.pair.mean_depth_uncertainty`). With a global shutter Δd depends on
v and Δt only through the reach v·Δt, so each distinct reach is computed once.
"""

from __future__ import annotations

import csv
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .design import converged_pair, pinhole_camera
from .pair import mean_depth_uncertainty

__all__ = ["FigureSetup", "run_experiments", "write_tables", "plot_figures", "reproduce"]


@dataclass(frozen=True)
class FigureSetup:
    width: int = 160
    height: int = 120
    hfov_deg: float = 60.0
    baseline_m: float = 0.5
    depth_range_m: tuple[float, float] = (0.5, 20.0)
    speeds_m_s: tuple[float, ...] = (0.7, 1.4, 2.1, 2.8)
    sync_errors_ms: tuple[float, ...] = tuple(np.linspace(0.0, 25.0, 11))
    converged_deg: float = 20.0
    convergences_deg: tuple[float, ...] = tuple(np.arange(0.0, 40.01, 2.5))
    convergence_sync_error_ms: float = 25.0
    principal_speed_m_s: float = 2.8
    hist_max_m: float = 2.0
    bins: int = 40
    extra: dict = field(default_factory=dict)

    def pair(self, convergence_deg: float):
        cam = pinhole_camera("cam", self.width, self.height, self.hfov_deg)
        return converged_pair(cam, self.baseline_m, convergence_deg)


def count_steps(setup: FigureSetup) -> int:
    reaches = {round(v * t, 12) for v in setup.speeds_m_s for t in setup.sync_errors_ms}
    return (
        2 * len(reaches)
        + len(setup.convergences_deg) * len(setup.speeds_m_s)
        + 2 * len(setup.sync_errors_ms)
        + 4
    )


def run_experiments(
    setup: FigureSetup = FigureSetup(), step: Callable[[str], None] | None = None
) -> dict[str, list[dict]]:
    """Compute the three experiments' tables (lists of rows). ``step(label)`` is called after each computation."""
    step = step or (lambda label: None)
    rng = setup.depth_range_m
    tables: dict[str, list[dict]] = {
        "dd_vs_dt": [],
        "dd_vs_convergence": [],
        "principal_vs_all": [],
        "distributions": [],
    }
    configs = {"parallel": 0.0, "converged": setup.converged_deg}
    for label, phi in configs.items():
        a, b = setup.pair(phi)
        by_reach: dict[float, object] = {}
        for v in setup.speeds_m_s:
            for t_ms in setup.sync_errors_ms:
                key = round(v * t_ms, 12)
                if key not in by_reach:
                    by_reach[key] = mean_depth_uncertainty(a, b, v, t_ms * 1e-3, depth_range_m=rng)
                    step(f"{label} v={v} Δt={t_ms:.1f} ms")
                r = by_reach[key]
                tables["dd_vs_dt"].append(
                    {
                        "arrangement": label,
                        "convergence_deg": phi,
                        "speed_m_s": v,
                        "sync_error_ms": float(t_ms),
                        "mean_uncertainty_m": r.mean_m,
                        "pairs": r.pairs,
                    }  # fmt: skip
                )
        v = setup.principal_speed_m_s
        for t_ms in setup.sync_errors_ms:
            r_all = by_reach.get(round(v * t_ms, 12)) or mean_depth_uncertainty(
                a, b, v, t_ms * 1e-3, depth_range_m=rng
            )
            r_pr = mean_depth_uncertainty(a, b, v, t_ms * 1e-3, depth_range_m=rng, principal_ray=True)
            step(f"{label} principal ray Δt={t_ms:.1f} ms")
            tables["principal_vs_all"].append(
                {
                    "arrangement": label,
                    "convergence_deg": phi,
                    "speed_m_s": v,
                    "sync_error_ms": float(t_ms),
                    "all_pairs_mean_m": r_all.mean_m,
                    "principal_ray_mean_m": r_pr.mean_m,
                    "all_pairs": r_all.pairs,
                    "principal_ray_pairs": r_pr.pairs,
                }  # fmt: skip
            )
        t_last = setup.sync_errors_ms[-1] * 1e-3
        for method, principal in (("all_pairs", False), ("principal_ray", True)):
            r = mean_depth_uncertainty(
                a, b, v, t_last, depth_range_m=rng, principal_ray=principal,
                hist_max_m=setup.hist_max_m, bins=setup.bins,
            )  # fmt: skip
            step(f"{label} {method} distribution")
            counts, edges = r.histogram
            total = max(int(counts.sum()), 1)
            for k in range(len(counts)):
                lo = float(edges[k]) if k < len(edges) - 1 else float(edges[-1])
                hi = float(edges[k + 1]) if k < len(edges) - 1 else float("inf")
                tables["distributions"].append(
                    {
                        "arrangement": label,
                        "method": method,
                        "bin_low_m": lo,
                        "bin_high_m": hi,
                        "count": int(counts[k]),
                        "share": counts[k] / total,
                    }  # fmt: skip
                )
    t = setup.convergence_sync_error_ms * 1e-3
    for phi in setup.convergences_deg:
        a, b = setup.pair(float(phi))
        for v in setup.speeds_m_s:
            r = mean_depth_uncertainty(a, b, v, t, depth_range_m=rng)
            step(f"φ={phi:.1f}° v={v}")
            tables["dd_vs_convergence"].append(
                {
                    "convergence_deg": float(phi),
                    "speed_m_s": v,
                    "sync_error_ms": setup.convergence_sync_error_ms,
                    "mean_uncertainty_m": r.mean_m,
                    "pairs": r.pairs,
                }  # fmt: skip
            )
    return tables


def write_tables(tables: dict[str, list[dict]], out_dir: Path) -> list[Path]:
    out = []
    for name, rows in tables.items():
        p = out_dir / f"{name}.csv"
        with p.open("w", newline="") as fh:
            writer = csv.DictWriter(fh, fieldnames=list(rows[0]))
            writer.writeheader()
            writer.writerows(rows)
        out.append(p)
    return out


def plot_figures(
    tables: dict[str, list[dict]], out_dir: Path, setup: FigureSetup = FigureSetup()
) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    written: list[Path] = []
    caption = (
        f"{setup.width}x{setup.height} px, {setup.hfov_deg:g}° HFOV, baseline {setup.baseline_m:g} m, "
        f"depth {setup.depth_range_m[0]:g}-{setup.depth_range_m[1]:g} m"
    )

    def save(fig, name):
        fig.tight_layout()
        for ext in ("png", "svg"):
            p = out_dir / f"{name}.{ext}"
            fig.savefig(p, dpi=130)
            written.append(p)
        plt.close(fig)

    rows = tables["dd_vs_dt"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4), sharey=True)
    for ax, label in zip(axes, ("parallel", "converged"), strict=True):
        sub = [r for r in rows if r["arrangement"] == label]
        for v in setup.speeds_m_s:
            pts = sorted((r["sync_error_ms"], r["mean_uncertainty_m"]) for r in sub if r["speed_m_s"] == v)
            ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=f"v = {v:g} m/s")
        phi = sub[0]["convergence_deg"]
        ax.set_title(f"{label} (φ = {phi:g}°)")
        ax.set_xlabel("sync error Δt (ms)")
        ax.grid(alpha=0.3)
    axes[0].set_ylabel("mean depth uncertainty Δd (m)")
    axes[0].legend()
    fig.suptitle(f"Mean Δd against Δt and speed ({caption})", fontsize=10)
    save(fig, "dd_vs_dt")

    rows = tables["dd_vs_convergence"]
    fig, ax = plt.subplots(figsize=(6, 4))
    for v in setup.speeds_m_s:
        pts = sorted((r["convergence_deg"], r["mean_uncertainty_m"]) for r in rows if r["speed_m_s"] == v)
        ax.plot(*zip(*pts, strict=True), marker="o", ms=3, label=f"v = {v:g} m/s")
    ax.set_xlabel("convergence φ (deg): camera 1 turned φ/2, camera 2 -φ/2")
    ax.set_ylabel("mean depth uncertainty Δd (m)")
    ax.set_title(f"Mean Δd against convergence, Δt = {setup.convergence_sync_error_ms:g} ms", fontsize=10)
    ax.grid(alpha=0.3)
    ax.legend()
    save(fig, "dd_vs_convergence")

    rows = tables["principal_vs_all"]
    dist = tables["distributions"]
    fig, axes = plt.subplots(1, 2, figsize=(10, 4))
    for label, style in (("parallel", "-"), ("converged", "--")):
        sub = sorted((r for r in rows if r["arrangement"] == label), key=lambda r: r["sync_error_ms"])
        x = [r["sync_error_ms"] for r in sub]
        axes[0].plot(
            x, [r["all_pairs_mean_m"] for r in sub], style, marker="o", ms=3, label=f"{label}: all pairs"
        )
        axes[0].plot(
            x,
            [r["principal_ray_mean_m"] for r in sub],
            style,
            marker="s",
            ms=3,
            label=f"{label}: principal ray",
        )
    axes[0].set_xlabel("sync error Δt (ms)")
    axes[0].set_ylabel("mean depth uncertainty Δd (m)")
    axes[0].set_title(
        f"All ray pairs against the principal ray, v = {setup.principal_speed_m_s:g} m/s", fontsize=10
    )
    axes[0].grid(alpha=0.3)
    axes[0].legend(fontsize=8)
    for label, style in (("parallel", "-"), ("converged", "--")):
        for method in ("all_pairs", "principal_ray"):
            sub = [
                r
                for r in dist
                if r["arrangement"] == label and r["method"] == method and np.isfinite(r["bin_high_m"])
            ]
            centres = [(r["bin_low_m"] + r["bin_high_m"]) / 2 for r in sub]
            axes[1].plot(
                centres, [r["share"] for r in sub], style, label=f"{label}: {method.replace('_', ' ')}"
            )
    axes[1].set_xlabel("Δd (m)")
    axes[1].set_ylabel("share of pairs")
    axes[1].set_title(f"Distribution of Δd, Δt = {setup.sync_errors_ms[-1]:g} ms", fontsize=10)
    axes[1].grid(alpha=0.3)
    axes[1].legend(fontsize=8)
    save(fig, "principal_vs_all")
    return written


def discretisation(
    setup: FigureSetup = FigureSetup(), speed_m_s: float = 2.8, sync_error_ms: float = 25.0
) -> list:
    """How much the answer owes to the pixel grid: the exact mean Δd at ``speed_m_s`` and ``sync_error_ms`` for the
    parallel and the converged pair at the setup's resolution and at half of it (same field of view). Eq. 5.2 is a
    mean over pixel pairs, so it changes with the resolution; the difference between the two is the
    discretisation error's order at the coarser grid, and at least says how settled the figure is."""
    from dataclasses import replace

    rows = []
    for label, phi in (("parallel", 0.0), ("converged", setup.converged_deg)):
        means = {}
        for w, h in ((setup.width, setup.height), (setup.width // 2, setup.height // 2)):
            a, b = replace(setup, width=w, height=h).pair(phi)
            means[(w, h)] = mean_depth_uncertainty(
                a, b, speed_m_s, sync_error_ms * 1e-3, depth_range_m=setup.depth_range_m
            ).mean_m
        (full, fm), (half, hm) = means.items()
        rows.append(
            {
                "arrangement": label,
                "speed_m_s": speed_m_s,
                "sync_error_ms": sync_error_ms,
                "resolution": f"{full[0]}x{full[1]}",
                "mean_uncertainty_m": fm,
                "half_resolution": f"{half[0]}x{half[1]}",
                "half_resolution_mean_m": hm,
                "relative_change": (hm - fm) / fm if fm else float("nan"),
            }
        )
    return rows


def reproduce(out_dir: str | Path, setup: FigureSetup = FigureSetup(), progress: bool = True) -> dict:
    """Run the experiments with a progress bar and write CSV, PNG and SVG into ``out_dir``."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    if progress:
        from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

        with Progress(
            TextColumn("[bold]sync figures"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn(),
            TextColumn("{task.description}"),
        ) as bar:  # fmt: skip
            task = bar.add_task("", total=count_steps(setup))
            tables = run_experiments(setup, step=lambda label: bar.update(task, advance=1, description=label))
    else:
        tables = run_experiments(setup)
    disc = discretisation(setup)
    path = out / "discretisation.csv"
    with path.open("w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(disc[0]))
        w.writeheader()
        w.writerows(disc)
    return {
        "csv": [*write_tables(tables, out), path],
        "plots": plot_figures(tables, out, setup),
        "tables": tables,
        "discretisation": disc,
    }
