"""`teleview sync`: camera synchronisation and depth uncertainty (thesis Paper II).

teleview sync figure --out figs/                      # the thesis's experiments as PNG, SVG and CSV
teleview sync design --rig rig.toml --speed 2.8 --max-uncertainty 0.05
teleview sync from-timestamps ../shared/data/kitti/raw_2011_09_26_drive_0001_timestamps --speed 2.8
teleview sync from-timestamps recording.mcap --speed 1.4
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail, require_finite
from teleview.motion.odometry import ODOMETRY_DRIFT

sync_app = typer.Typer(
    name="sync",
    help="Camera synchronisation and depth uncertainty (Paper II): an object moving at speed v, seen by two "
    "cameras Δt apart, can lie anywhere on a stretch Δd of each ray. Reproduce the thesis's figures, find the "
    "sync accuracy a rig needs, and measure a recording's sync errors and the depth uncertainty they cause.",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(sync_app, name="sync")


def _depth_range(depth_min: float, depth_max: float) -> tuple[float, float] | None:
    if math.isnan(depth_min) or math.isnan(depth_max) or math.isinf(depth_min):
        fail(
            f"--depth-min {depth_min} and --depth-max {depth_max} must be numbers (--depth-max 0: unlimited)"
        )
    if depth_max <= 0 or math.isinf(depth_max):
        return None if depth_min <= 0 else (depth_min, math.inf)
    if not 0 <= depth_min < depth_max:
        fail(f"--depth-min {depth_min} must be >= 0 and below --depth-max {depth_max}")
    return depth_min, depth_max


@sync_app.command("figure")
def figure_cmd(
    out: Path = typer.Option(..., "--out", "-o", help="folder for the PNG, SVG and CSV files"),
    width: int = typer.Option(160, min=8, help="camera width in pixels (height is 3/4 of it)"),
    hfov: float = typer.Option(60.0, help="horizontal field of view, degrees"),
    baseline: float = typer.Option(0.5, help="camera spacing, metres"),
    depth_min: float = typer.Option(0.5, help="nearest depth that counts, metres"),
    depth_max: float = typer.Option(20.0, help="farthest depth that counts, metres"),
    force: bool = typer.Option(False, "--force", help="write into an output folder that is not empty"),
) -> None:
    """Reproduce Paper II's experiments: mean Δd against Δt (0-25 ms) and speed (0.7-2.8 m/s) for a parallel and
    a 20°-converged pair; mean Δd against convergence 0-40°; all ray pairs against the principal ray. Exact means
    over all pixel pairs at --width x 3/4 of it. The means depend on that resolution: the command also gives the mean
    Δd at 25 ms and 2.8 m/s at half the resolution, so you see how settled the figures are. Writes dd_vs_dt,
    dd_vs_convergence, principal_vs_all (.png, .svg, .csv), distributions.csv and discretisation.csv."""
    from teleview.files import check_output
    from teleview.sync.figures import FigureSetup, reproduce

    if width % 4:
        fail(f"--width {width} must be a multiple of 4 (4:3 images)")
    if width > 4096:
        fail(f"--width {width}: at most 4096 pixels (the means are exact over all pixel pairs)")
    require_finite(hfov=hfov, baseline=baseline)
    if not 0 < hfov < 180:
        fail(f"--hfov {hfov}: expected a field of view between 0 and 180 degrees")
    if not 0 < baseline <= 1e3:
        fail(f"--baseline {baseline}: expected a camera spacing in (0, 1000] metres")
    _depth_range(depth_min, depth_max)
    check_output(out, force=force, folder=True)
    setup = FigureSetup(
        width=width,
        height=width * 3 // 4,
        hfov_deg=hfov,
        baseline_m=baseline,
        depth_range_m=(depth_min, depth_max),
    )
    res = reproduce(out, setup)
    for p in res["plots"] + res["csv"]:
        typer.echo(str(p))
    for d in res["discretisation"]:
        typer.echo(
            f"{d['arrangement']}: mean Δd at {d['sync_error_ms']:g} ms, {d['speed_m_s']:g} m/s = "
            f"{d['mean_uncertainty_m']:.4f} m at {d['resolution']} px (exact over all pixel pairs); "
            f"{d['half_resolution_mean_m']:.4f} m at {d['half_resolution']} ({d['relative_change']:+.1%})"
        )


@sync_app.command("design")
def design_cmd(
    rig: Path = typer.Option(
        ..., "--rig", help="rig description (rig.toml, KITTI calibration, OpenCV YAML/XML)"
    ),
    speed: float = typer.Option(..., "--speed", help="largest object speed, m/s"),
    max_uncertainty: float = typer.Option(
        ..., "--max-uncertainty", help="largest acceptable depth uncertainty, m"
    ),
    percentile: float | None = typer.Option(
        None,
        "--percentile",
        help="also keep this percentile (e.g. 95) of Δd under the limit, not just the mean",
    ),
    depth_min: float = typer.Option(0.5, help="nearest depth that counts, metres"),
    depth_max: float = typer.Option(20.0, help="farthest depth that counts, metres (0: unlimited)"),
    max_sync_ms: float = typer.Option(100.0, help="largest sync error searched, ms"),
    rolling_shutter: bool = typer.Option(True, help="use each camera's line_time_ns (rolling shutter)"),
    samples: int = typer.Option(20000, min=100, help="pixel pairs sampled per estimate"),
    seed: int = typer.Option(0, help="random seed"),
    rectified: bool = typer.Option(True, help="KITTI raw: use the rectified cameras"),
    json_out: Path | None = typer.Option(None, "--json", help="also write the answer as JSON"),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """What sync accuracy the rig needs: per camera pair, the largest sync error Δt that keeps the mean depth
    uncertainty (eq. 5.2, and with --percentile that percentile of Δd too) at or under --max-uncertainty for
    objects moving up to --speed. Pixel pairs are sampled from each camera's own resolution (shown per pair), so
    the answer is the rig's, up to the sampling error of its 95 % interval; progress is shown per sample."""
    from rich.console import Console
    from rich.table import Table

    from teleview.files import check_output, write_text
    from teleview.rig import RigError
    from teleview.rig.load import load_rig, rig_format
    from teleview.sync.design import required_sync
    from teleview.sync.rig_matrix import rig_cameras

    require_finite(speed=speed, max_uncertainty=max_uncertainty, max_sync_ms=max_sync_ms)
    if not 0 <= speed <= 1e3:
        fail(f"--speed must be 0 to 1000 m/s, got {speed}")
    if max_uncertainty <= 0:
        fail(f"--max-uncertainty must be > 0 m, got {max_uncertainty}")
    if percentile is not None and not 0 < percentile < 100:
        fail(f"--percentile must be between 0 and 100, got {percentile}")
    if not 0 < max_sync_ms <= 1e5:
        fail(f"--max-sync-ms must be in (0, 100000] ms, got {max_sync_ms}")
    if samples > 10_000_000:
        fail(f"--samples must be at most 10000000, got {samples}")
    if json_out is not None:
        check_output(json_out, force=force, inputs=[rig], option="--json")
    try:
        r = load_rig(rig, rectified=rectified) if rig_format(rig) == "kitti-raw" else load_rig(rig)
        specs = rig_cameras(r)
    except RigError as exc:
        fail(str(exc))
    rng = _depth_range(depth_min, depth_max)
    stats = [None] if percentile is None else [None, percentile]
    rows = []
    console = Console()
    import time

    n_pairs = len(specs) * (len(specs) - 1) // 2
    t_start = time.monotonic()
    with console.status("sampling pixel pairs ...") as status:
        for i in range(len(specs)):
            for j in range(i + 1, len(specs)):
                label = f"pair {len(rows) + 1}/{n_pairs} {specs[i].name} - {specs[j].name}"
                status.update(label)

                def step(k, dt_s, label=label):
                    status.update(
                        f"{label}: sample {k}, Δt {dt_s * 1e3:.3f} ms, {time.monotonic() - t_start:.0f} s"
                    )

                answers = [
                    required_sync(
                        specs[i],
                        specs[j],
                        speed,
                        max_uncertainty,
                        percentile=q,
                        depth_range_m=rng,
                        rolling_shutter=rolling_shutter,
                        max_sync_error_s=max_sync_ms * 1e-3,
                        samples=samples,
                        seed=seed,
                        on_step=step,
                    )  # fmt: skip
                    for q in stats
                ]
                best = min(answers, key=lambda a: a.max_sync_error_s)
                res = [f"{s.model.width}x{s.model.height}" for s in (specs[i], specs[j])]
                rows.append({"pair": [specs[i].name, specs[j].name], "answers": [a.as_dict() for a in answers],
                             "required_sync_ms": best.max_sync_error_s * 1e3, "bounded": best.bounded,
                             "resolution_px": res})  # fmt: skip
    table = Table(title=f"sync needed for Δd <= {max_uncertainty:g} m at {speed:g} m/s ({r.name})")
    table.add_column("camera pair")
    table.add_column("pixels")
    table.add_column("max sync error (ms)", justify="right")
    table.add_column("limited by")
    table.add_column("mean Δd there (m, 95% CI)", justify="right")
    for row in rows:
        best = min(row["answers"], key=lambda a: a["max_sync_error_ms"])
        ms = f"{row['required_sync_ms']:.3f}" + ("" if row["bounded"] else f" (>= {max_sync_ms:g}: any)")
        lo, hi = best["mean_ci_m"]
        px = row["resolution_px"]
        table.add_row(
            " - ".join(row["pair"]), px[0] if px[0] == px[1] else " / ".join(px), ms, best["statistic"],
            f"{best['mean_m']:.4f} [{lo:.4f}, {hi:.4f}]",
        )  # fmt: skip
    console.print(table)
    console.print(
        f"{samples} pixel pairs sampled per estimate from each camera's own pixels; Δd depends on the resolution, "
        "so a camera with other pixels needs its own answer",
        highlight=False,
    )
    if json_out is not None:
        payload = {"rig": str(rig), "speed_m_s": speed, "max_uncertainty_m": max_uncertainty,
                   "percentile": percentile, "depth_range_m": rng, "pairs": rows}  # fmt: skip
        write_text(json_out, json.dumps(payload, indent=2))


@sync_app.command("from-timestamps")
def from_timestamps_cmd(
    path: Path = typer.Argument(
        ..., help="KITTI raw drive folder (image_00/timestamps.txt ...) or a teleview .mcap"
    ),
    speed: float = typer.Option(2.8, "--speed", help="largest object speed, m/s"),
    rig: Path | None = typer.Option(
        None,
        "--rig",
        help="rig for the camera geometry (KITTI: default the calibration in the parent folder, "
        "else KITTI's published stereo geometry; MCAP: the rig in the file)",
    ),  # fmt: skip
    streams: str | None = typer.Option(
        None, help="comma-separated KITTI streams (default image_00..03, velodyne_points, oxts)"
    ),
    depth_min: float = typer.Option(0.5, help="nearest depth that counts, metres"),
    depth_max: float = typer.Option(80.0, help="farthest depth that counts, metres (0: unlimited)"),
    precision: float = typer.Option(0.05, help="relative half-width of the 95% interval of each mean Δd"),
    resolution_scale: float = typer.Option(
        1.0,
        "--resolution-scale",
        help="evaluate Δd with each camera's image scaled by this factor (1, the default: the rig's own "
        "pixels). Δd is a mean over pixel pairs, so it changes with the resolution: below 1 answers for a coarser "
        "camera, not faster for the same one",
    ),
    seed: int = typer.Option(0, help="random seed"),
    machine_speed: float = typer.Option(
        0.0,
        "--machine-speed",
        help="the rig's own speed, m/s (a driving machine): every static point then moves at it relative to the "
        "rig, so each pair also shows what that costs, and what is left once the view pipeline compensates "
        "the ego-motion",
    ),
    motion_error: float = typer.Option(
        ODOMETRY_DRIFT,
        "--motion-error",
        help="the share of the machine's speed the ego-motion misses (0.012: lidar odometry's drift); the "
        "compensated effect is the effect at this share of --machine-speed",
    ),
    json_out: Path | None = typer.Option(None, "--json", help="also write the report as JSON"),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Each sensor pair's sync-error distribution from capture-time logs, and the depth uncertainty it causes:
    for camera pairs the mean Δd (eq. 5.2) at the mean and the 95th-percentile |Δt|; for pairs with a lidar or
    an IMU, how far an object at --speed moves in that time. Δd is sampled from the cameras' own pixels (shown in
    the table) with a 95 % interval of relative half-width --precision."""
    from rich.console import Console
    from rich.table import Table

    from teleview.files import check_output, write_text
    from teleview.rig import RigError
    from teleview.sync.fromlogs import analyse_logs
    from teleview.sync.timestamps import TimestampError

    require_finite(
        speed=speed, precision=precision, resolution_scale=resolution_scale, machine_speed=machine_speed,
        motion_error=motion_error,
    )  # fmt: skip
    if not 0 <= speed <= 1e3:
        fail(f"--speed must be 0 to 1000 m/s, got {speed}")
    if not 0 <= machine_speed <= 1e3:
        fail(f"--machine-speed must be 0 to 1000 m/s, got {machine_speed}")
    if not 0 <= motion_error <= 1:
        fail(f"--motion-error must be 0 to 1 (a share of the machine's speed), got {motion_error}")
    if not 0 < precision < 1:
        fail(f"--precision must be between 0 and 1 (a relative half-width), got {precision}")
    if not 0 < resolution_scale <= 4:
        fail(f"--resolution-scale must be in (0, 4], got {resolution_scale}")
    if json_out is not None:
        check_output(json_out, force=force, inputs=[path, rig], option="--json")
    try:
        report = analyse_logs(
            path, speed_m_s=speed, rig_path=rig,
            streams=[s.strip() for s in streams.split(",")] if streams else None,
            depth_range_m=_depth_range(depth_min, depth_max), rel_half_width=precision, scale=resolution_scale, seed=seed,
            machine_speed_m_s=machine_speed, motion_error=motion_error,
        )  # fmt: skip
    except (TimestampError, RigError, FileNotFoundError) as exc:
        fail(str(exc))
    console = Console(width=max(Console().width, 110))
    table = Table(title=f"sync errors in {path.name}; geometry: {report['geometry']}; v = {speed:g} m/s")
    for col in ("pair", "pixels", "frames", "mean Δt ms", "sd ms", "p95 |Δt| ms", "max |Δt| ms", "at mean |Δt|",
                "at p95 |Δt|"):  # fmt: skip
        table.add_column(col, justify="left" if col == "pair" else "right")
    for row in report["pairs"]:
        s = row["sync"]
        eff = row["effect"]
        if eff["kind"] == "depth_uncertainty":
            e1 = f"Δd {eff['at_mean_abs']['mean_m']:.4f} m"
            e2 = f"Δd {eff['at_p95_abs']['mean_m']:.4f} m"
        else:
            e1 = f"moves {eff['at_mean_abs_m']:.4f} m"
            e2 = f"moves {eff['at_p95_abs_m']:.4f} m"
        px = eff.get("resolution_px", ["", ""])
        table.add_row(" - ".join(row["sensors"]), px[0] if px[0] == px[1] else " / ".join(px), str(s["frames"]),
                      f"{s['mean_ms']:+.3f}", f"{s['std_ms']:.3f}",
                      f"{s['p95_abs_ms']:.3f}", f"{s['max_abs_ms']:.3f}", e1, e2)  # fmt: skip
    console.print(table)
    if machine_speed > 0:
        ego = Table(
            title=f"the machine moving at {machine_speed:g} m/s: its effect on static points, without and with "
            f"ego-motion compensation (velocity known to {100 * motion_error:g} %)"
        )
        for col in ("pair", "at mean |Δt|", "compensated", "at p95 |Δt|", "compensated "):
            ego.add_column(col, justify="left" if col == "pair" else "right")
        for row in report["pairs"]:
            e = row.get("ego_motion")
            if e is None:
                continue
            word = "Δd" if e["kind"] == "depth_uncertainty" else "moves"
            cells = [
                f"{word} {e[k][part]:.4f} m"
                for k in ("at_mean_abs", "at_p95_abs")
                for part in ("uncompensated_m", "compensated_m")
            ]
            ego.add_row(" - ".join(row["sensors"]), *cells)
        console.print(ego)
    if json_out is not None:
        write_text(json_out, json.dumps(report, indent=2, default=float))


@sync_app.command("optimise")
def optimise_cmd(
    speed: float = typer.Option(2.8, "--speed", help="largest object speed, m/s"),
    sync_ms: float = typer.Option(25.0, "--sync-ms", help="sync error between the two cameras, ms"),
    min_overlap: float = typer.Option(0.7, help="share of camera 1's view camera 2 must also see (0-1)"),
    overlap_depth: float = typer.Option(5.0, help="depth at which the overlap is measured, metres"),
    baselines: str = typer.Option("0.5", help="comma-separated baselines to try, metres"),
    max_convergence: float = typer.Option(40.0, help="largest convergence φ tried, degrees"),
    step: float = typer.Option(2.5, help="convergence step, degrees"),
    width: int = typer.Option(160, min=8, help="camera width in pixels (4:3)"),
    hfov: float = typer.Option(60.0, help="horizontal field of view, degrees"),
    depth_min: float = typer.Option(0.5, help="nearest depth that counts, metres"),
    depth_max: float = typer.Option(20.0, help="farthest depth that counts, metres (0: unlimited)"),
) -> None:
    """Past the thesis: the convergence (and baseline) of a camera pair with the least mean depth uncertainty
    among the arrangements whose views still overlap by --min-overlap at --overlap-depth (camera 1 turned φ/2,
    camera 2 -φ/2, exact means)."""
    import numpy as np
    from rich.console import Console
    from rich.table import Table

    from teleview.sync.design import optimise_convergence, pinhole_camera

    require_finite(
        speed=speed, sync_ms=sync_ms, min_overlap=min_overlap, overlap_depth=overlap_depth, hfov=hfov
    )
    if not 0 <= speed <= 1e3:
        fail(f"--speed must be 0 to 1000 m/s, got {speed}")
    if not 0 <= sync_ms <= 1e5:
        fail(f"--sync-ms must be 0 to 100000 ms, got {sync_ms}")
    if not 0 <= min_overlap <= 1:
        fail(f"--min-overlap must be 0 to 1, got {min_overlap}")
    if not 0 < overlap_depth <= 1e4:
        fail(f"--overlap-depth must be in (0, 10000] m, got {overlap_depth}")
    if not 0 < hfov < 180:
        fail(f"--hfov {hfov}: expected a field of view between 0 and 180 degrees")
    if not (0 <= max_convergence <= 180 and 0 < step <= 180):
        fail(
            f"--max-convergence must be 0 to 180 and --step in (0, 180] degrees, got {max_convergence}, {step}"
        )
    if width > 4096:
        fail(f"--width {width}: at most 4096 pixels")
    try:
        bases = [float(b) for b in baselines.split(",")]
    except ValueError:
        fail(f"--baselines must be comma-separated numbers in metres, got {baselines!r}")
    if not bases or len(bases) > 100 or not all(0 < b <= 1e3 for b in bases):
        fail(f"--baselines must be 1 to 100 comma-separated baselines in (0, 1000] metres, got {baselines!r}")
    try:
        res = optimise_convergence(
            pinhole_camera("cam", width, width * 3 // 4, hfov), speed_m_s=speed, sync_error_s=sync_ms * 1e-3,
            min_overlap=min_overlap, overlap_depth_m=overlap_depth, baselines_m=bases,
            convergence_deg=tuple(np.arange(0.0, max_convergence + 1e-9, step)),
            depth_range_m=_depth_range(depth_min, depth_max),
        )  # fmt: skip
    except ValueError as exc:
        fail(str(exc))
    table = Table(title=f"mean Δd at v = {speed:g} m/s, Δt = {sync_ms:g} ms (overlap at {overlap_depth:g} m)")
    for col in ("baseline m", "convergence °", "overlap", "mean Δd m", ""):
        table.add_column(col, justify="right")
    for r in res.table:
        best = r["baseline_m"] == res.baseline_m and r["convergence_deg"] == res.convergence_deg
        mark = "best" if best else ("" if r["overlap"] >= min_overlap else "overlap too small")
        table.add_row(f"{r['baseline_m']:g}", f"{r['convergence_deg']:g}", f"{r['overlap']:.2f}",
                      f"{r['mean_uncertainty_m']:.4f}", mark)  # fmt: skip
    Console().print(table)
