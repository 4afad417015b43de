"""`teleview calib`: calibrate cameras from board images, assess calibration against identity constraints, and
refine camera-lidar extrinsics."""

from __future__ import annotations

import json
import math
from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail

#: the --model help of the commands that calibrate (the names are teleview.calibration.models.LENS_MODELS)
MODEL_HELP = (
    "Lens model, by its free distortion coefficients: k1k2 (Zhang's; OpenCV's CALIB_ZERO_TANGENT_DIST | "
    "CALIB_FIX_K3), k1k2k3 (radial only), pinhole4 (k1 k2 p1 p2, Bouguet's), pinhole5 (k1 k2 p1 p2 k3, OpenCV's "
    "default), rational8 (k1..k6 p1 p2), fisheye (k1..k4 of OpenCV's fisheye model)."
)
FIX_HELP = (
    "Hold a parameter at a value instead of solving for it, NAME=VALUE (k1..k6, p1, p2, fx, fy, cx, cy; "
    "fisheye k1..k4); NAME alone holds it at 0. Repeat for several: --fix k3=0 --fix cx=319.5."
)


def _parse_fix(items: list[str]) -> dict[str, float]:
    """--fix NAME=VALUE (or NAME, meaning 0) items as a dict; a bad item is a one-line user error."""
    out: dict[str, float] = {}
    for item in items:
        name, eq, value = item.partition("=")
        name = name.strip()
        try:
            out[name] = float(value) if eq else 0.0
        except ValueError:
            fail(f"--fix {item!r}: expected NAME=VALUE with a number, e.g. k3=0 or cx=319.5")
        if not name or not math.isfinite(out[name]):
            fail(f"--fix {item!r}: expected NAME=VALUE with a finite number, e.g. k3=0 or cx=319.5")
    return out


def _lens(model: str, fix: list[str]):
    """The lens model of --model and --fix, or a one-line user error naming the option."""
    from teleview.calibration.models import lens_model

    try:
        return lens_model(model, _parse_fix(fix))
    except ValueError as exc:
        fail(f"--model {model!r}" + (f" --fix {' '.join(fix)}" if fix else "") + f": {exc}")


calib_app = typer.Typer(
    name="calib",
    help="Calibration (thesis Paper I): target-based calibration of one camera or a rig in one bundle adjustment "
    "(writes rig.toml), the identity-constraint assessment on the simulated dolly with box plots, and "
    "camera-lidar extrinsics refinement.",
    no_args_is_help=True,
)


def register(app: typer.Typer) -> None:
    app.add_typer(calib_app, name="calib")


@calib_app.command("target")
def target(
    images: list[Path] = typer.Argument(
        ...,
        help="Board images. The file stem gives camera and frame: "
        "left01.jpg is camera 'left', frame '01' (see --name-pattern).",
    ),
    board: Path = typer.Option(..., "--board", help="Board TOML (examples/calib/*.toml)."),
    out: Path = typer.Option(Path("rig.toml"), "--out", help="Where to write the calibrated rig."),
    model: str = typer.Option("pinhole5", "--model", help=MODEL_HELP),
    fix: list[str] = typer.Option([], "--fix", metavar="NAME=VALUE", help=FIX_HELP),
    name_pattern: str = typer.Option(
        r"(?P<camera>.*?)[_-]?(?P<frame>\d+)$",
        "--name-pattern",
        help="Regex on the file stem with groups camera and frame (and optionally station, for cameras on a moving rig).",
    ),
    report: Path | None = typer.Option(None, "--report", help="Folder for report.md and per-camera figures."),
    rig_name: str = typer.Option("calibrated", "--rig-name", help="Name of the rig in rig.toml."),
    no_outliers: bool = typer.Option(False, "--keep-outliers", help="Do not reject outlier corners."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Detect the board in IMAGES, calibrate all cameras jointly, write rig.toml (rig frame = first camera)."""
    import time

    from rich.console import Console
    from rich.table import Table

    from teleview.calibration.calibrate import CalibrationError, calibrate_rig, views_from_detections
    from teleview.calibration.detect import detect_images
    from teleview.calibration.targets import BoardError, load_board
    from teleview.files import check_output
    from teleview.rig.toml_io import save_rig

    console = Console(width=max(Console().width, 150))
    lens = _lens(model, fix)
    missing = [str(p) for p in images if not p.is_file()]
    if missing:
        fail(f"image file(s) not found: {', '.join(missing[:5])}")
    check_output(out, force=force, inputs=[*images, board])
    if report is not None:
        check_output(report, force=force, inputs=[*images, board, out], option="--report", folder=True)
    try:
        b = load_board(board)
    except BoardError as exc:
        fail(str(exc))
    t0 = time.perf_counter()
    det = detect_images(images, b, progress=True)
    for path, why in det.skipped:
        console.print(f"[yellow]skipped[/] {path}: {why}")
    try:
        views, sizes = views_from_detections(det.detections, name_pattern)
        cal = calibrate_rig(views, sizes, model=lens, reject_outliers=not no_outliers)
    except (CalibrationError, ValueError) as exc:
        fail(str(exc))
    elapsed = time.perf_counter() - t0
    table = Table(
        title=f"{len(det.detections)} images used, {len(det.skipped)} skipped, {elapsed:.1f} s; "
        f"lens model {lens.describe()}"
    )
    for col in ("camera", "RMS px", "fx", "fy", "cx", "cy", "distortion"):
        table.add_column(col)
    for name, cam in cal.cameras.items():
        s = cal.std[name]
        table.add_row(
            name,
            f"{cal.rms_px[name]:.3f}",
            *(
                f"{getattr(cam, n):.2f}±{s[n]:.2f}" if n in lens.free else f"{getattr(cam, n):.2f} held"
                for n in ("fx", "fy", "cx", "cy")
            ),
            ", ".join(f"{d:.3g}" for d in cam.dist),
        )
    console.print(table)
    from teleview.geometry import rvec_from_rotation

    first = cal.camera_names[0]
    for name in cal.camera_names[1:]:
        t = cal.camera_from_camera(name, first)
        console.print(
            f"{name}_from_{first}: om = {rvec_from_rotation(t[:3, :3]).round(5).tolist()} rad, "
            f"T = {(t[:3, 3] * 1000).round(3).tolist()} mm, |T| = {1000 * float((t[:3, 3] ** 2).sum() ** 0.5):.2f} mm"
        )
    save_rig(cal.to_rig(rig_name), out)
    console.print(f"wrote {out}")
    if report is not None:
        from teleview.calibration.report import write_report

        console.print(f"wrote {write_report(cal, report, det.skipped)}")


@calib_app.command("assess")
def assess(
    figure: Path | None = typer.Option(
        None, "--figure", help="Box plots like the thesis's Fig. 5.4 (.png or .svg)."
    ),
    json_out: Path | None = typer.Option(None, "--json", help="Write the measures as JSON."),
    noise_px: float = typer.Option(
        0.2, "--noise-px", help="Corner noise of the simulated dolly (pixels, per axis)."
    ),
    placements: int = typer.Option(
        12, "--placements", help="Board placements the dolly runs its program for."
    ),
    model: str = typer.Option("pinhole5", "--model", help=MODEL_HELP),
    rig_path: Path | None = typer.Option(
        None, "--rig", help="Assess this calibration (any rig format) instead of simulating: needs --grid."
    ),
    grid_path: Path | None = typer.Option(
        None,
        "--grid",
        help="TOML telling each view's \\[row, column] and the known spacings (docs/calibration.md).",
    ),
    targetless: Path | None = typer.Option(
        None,
        "--targetless",
        help="Keep the rendered views and the structure-from-motion model of the targetless calibration in this "
        "folder (default: a temporary folder, removed afterwards).",
    ),
    target_only: bool = typer.Option(
        False,
        "--target-only",
        help="Only the target-based calibrations (seconds): leave out the targetless one (structure from motion, "
        "about 40 s).",
    ),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """The thesis's identity-constraint assessment (Paper I): target-based against targetless calibration.

    By default on the simulated dolly (3 cameras x 5 positions, a board shown at each): calibrate the 15 views
    from the board as independent cameras (Zhang's method, as the thesis's AMCC) and with the rig constraint, and
    from ordinary images of a textured scene by structure from motion (pycolmap, scaled by the known dolly travel;
    the thesis's Bundler and VisualSFM); score each against the constraints and the exact ground truth. Shows
    each step on stderr; about a minute on 2 cores (seconds with --target-only). With --rig and --grid: score a
    calibration of your own grid dataset against its constraints."""
    from rich.console import Console

    from teleview.calibration.assessment import assess_grid, box_plots, estimate_from_cameras
    from teleview.calibration.simulate import DollyConfig
    from teleview.files import check_output, write_text

    if not (0 <= noise_px <= 100):
        fail(f"--noise-px must be 0 to 100 pixels, got {noise_px}")
    if not (1 <= placements <= 1000):
        fail(f"--placements must be 1 to 1000, got {placements}")
    console = Console()
    if (rig_path is None) != (grid_path is None):
        fail("--rig and --grid go together: a calibration and the grid its views form")
    inputs = [rig_path, grid_path]
    if figure is not None:
        check_output(figure, force=force, inputs=inputs, option="--figure")
    if json_out is not None:
        check_output(json_out, force=force, inputs=[*inputs, figure], option="--json")
    if targetless is not None:
        if target_only:
            fail("--targetless keeps the targetless calibration's files: it cannot go with --target-only")
        check_output(targetless, force=force, inputs=inputs, option="--targetless", folder=True)
    lens = _lens(model, [])
    model = lens.layout
    if rig_path is not None:
        from teleview.calibration.assessment import load_grid
        from teleview.rig.load import load_rig
        from teleview.rig.model import RigError

        try:
            rig = load_rig(rig_path)
            grid, rows, cols, col_sp, row_sp = load_grid(grid_path, set(rig.cameras))
        except (RigError, ValueError) as exc:
            fail(str(exc))
        cams = {f"cam{r}@pos{c}": rig.camera(name) for (r, c), name in grid.items()}
        est = estimate_from_cameras(cams, rows, cols, rig.name, model)
        a = assess_grid(est, rows, cols, col_sp, row_sp)
        console.print_json(json.dumps(a.summary()))
        if figure is not None:
            box_plots([a], figure)
            console.print(f"wrote {figure}")
        if json_out is not None:
            write_text(json_out, json.dumps(a.summary(), indent=2))
        return
    import time

    from teleview.calibration.dolly_assessment import assess_dolly

    t_start = time.perf_counter()
    results = assess_dolly(
        DollyConfig(noise_px=noise_px, n_placements=placements),
        lens,
        target_only=target_only,
        keep=targetless,
        progress=lambda text: typer.echo(text, err=True),
    )
    typer.echo(f"done in {time.perf_counter() - t_start:.0f} s", err=True)
    summary = [a.summary() for a in results]
    kinds = "target-based (board)" + ("" if target_only else " against targetless (structure from motion)")
    console.print(f"{kinds}, scored against the identity constraints and the exact cameras:")
    for s in summary:
        t = s["truth"]
        console.print(
            f"[bold]{s['method']}[/]: column distance MSE {s['column_distance_mse_mm2']:.5f} mm², row distance MSE "
            f"{s['row_distance_mse_mm2']:.5f} mm², worst focal error {100 * t['focal_rel_error']:.4f} %, worst "
            f"column distance error {100 * t['column_distance_rel_error']:.4f} %, worst rotation between rigid "
            f"cameras {t['column_rotation_error_deg']:.4f}°"
        )
    if figure is not None:
        box_plots(results, figure)
        console.print(f"wrote {figure}")
    if json_out is not None:
        write_text(
            json_out,
            json.dumps(
                {
                    "config": {
                        "noise_px": noise_px,
                        "placements": placements,
                        "model": lens.name,
                        "lens_model": lens.describe(),
                        "targetless": not target_only,
                    },
                    "methods": summary,
                },
                indent=2,
            ),
        )
        console.print(f"wrote {json_out}")


@calib_app.command("targetless")
def targetless(
    images: list[Path] = typer.Argument(..., help="Ordinary scene images, all in one folder (PNG/JPEG)."),
    known_distance: tuple[str, str, float] = typer.Option(
        ...,
        "--known-distance",
        metavar="IMAGE_A IMAGE_B METRES",
        help="Two image names (without extension) and the distance in metres between their camera centres, "
        "the scale, as three values: --known-distance cam0@pos0 cam0@pos4 0.4",
    ),
    grid_path: Path | None = typer.Option(
        None,
        "--grid",
        help="Rig grid TOML (as for `assess`): each image's \\[camera, position]. Holds the rig structure: one set "
        "of intrinsics per physical camera, one relative pose per camera down the positions.",
    ),
    work: Path = typer.Option(Path("colmap"), "--work", help="Folder for COLMAP's database and model."),
    out: Path = typer.Option(Path("rig.toml"), "--out", help="Where to write the cameras (one per image)."),
    rig_name: str = typer.Option("targetless", "--rig-name", help="Name of the rig in rig.toml."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Targetless calibration by structure from motion (pycolmap: SIFT, exhaustive matching, incremental
    mapping; about 40 s for 15 images of 1280x800 on 2 cores). Every image gets its own camera in rig.toml,
    expressed in the first image's camera frame."""
    from teleview.calibration.assessment import load_grid
    from teleview.calibration.targetless import calibrate_targetless
    from teleview.files import check_output
    from teleview.rig.model import CameraSpec, Rig
    from teleview.rig.toml_io import save_rig

    missing = [str(p) for p in images if not p.is_file()]
    if missing:
        fail(f"image file(s) not found: {', '.join(missing[:5])}")
    stems = [p.stem for p in images]
    for name in known_distance[:2]:
        if name not in stems:
            fail(f"--known-distance: {name!r} is not one of the images ({', '.join(stems[:5])}...)")
    if not 0 < known_distance[2] < 1e4:
        fail(f"--known-distance: the distance must be positive metres (below 10 km), got {known_distance[2]}")
    check_output(out, force=force, inputs=[*images, grid_path])
    check_output(work, force=True, inputs=[*images, grid_path, out], option="--work", folder=True)
    grid = None
    if grid_path is not None:
        try:
            cells = load_grid(grid_path, set(stems))[0]
        except ValueError as exc:
            fail(str(exc))
        grid = {name: rc for rc, name in cells.items()}
    try:
        res = calibrate_targetless(images, work, known_distance, grid=grid)
    except ValueError as exc:
        fail(str(exc))
    timing = ", ".join(f"{k} {v:.1f} s" for k, v in res.timing_s.items())
    typer.echo(
        f"registered {len(res.cameras)}/{len(images)} images, reprojection {res.mean_reprojection_error_px:.3f} px"
        + (f", rig-constrained {res.rig_rms_px:.3f} px" if res.rig_rms_px is not None else "")
        + f"; {timing}"
    )
    if res.unregistered:
        typer.echo(f"not registered: {', '.join(res.unregistered)}")
    first = min(res.cameras)
    rig_from_world = res.cameras[first].camera_from_world
    cams = {n: CameraSpec(c.with_pose(rig_from_world @ c.world_from_camera)) for n, c in res.cameras.items()}
    save_rig(Rig(rig_name, cams), out)
    typer.echo(f"wrote {out}")


def _refine_with_restarts(frames, start, offset: float, restarts: int):
    """refine_lidar_with_restarts with a progress bar, then a table of the ends and their spread."""
    from rich.console import Console
    from rich.progress import Progress
    from rich.table import Table

    from teleview.calibration.lidar_camera import refine_lidar_with_restarts

    with Progress(transient=True) as bar:
        task = bar.add_task("refining from each start", total=restarts + 1)
        est, info = refine_lidar_with_restarts(
            frames, start, restarts, edge_offset=offset, progress=lambda _run: bar.advance(task)
        )
    table = Table(
        title="ends from each start, per axis from the kept end (camera frame: x right, y down, z forward)"
    )
    for col in ("start", "cost", "", "x cm", "y cm", "z cm", "rx deg", "ry deg", "rz deg"):
        table.add_column(col, justify="right")
    for k, e in enumerate(info["ends"]):
        mark = " *" if e["camera_from_lidar"] is est else ""
        table.add_row(
            ("rig" if k == 0 else str(k)) + mark,
            f"{e['cost']:.1f}",
            "equal" if e["equal"] else "costlier",
            *(f"{v * 100:+.2f}" for v in e["translation_m"]),
            *(f"{v:+.3f}" for v in e["rotation_deg"]),
        )
    Console().print(table)
    st, sr = info["spread_translation_m"] * 100, info["spread_rotation_deg"]
    equal = sum(e["equal"] for e in info["ends"])
    typer.echo(
        f"spread over the {equal} of {restarts + 1} ends as cheap as the kept one (within 0.1 %): "
        f"({st[0]:.2f}, {st[1]:.2f}, {st[2]:.2f}) cm, ({sr[0]:.3f}, {sr[1]:.3f}, {sr[2]:.3f}) deg; a correction "
        "within it is no evidence of drift. Costlier ends fell into wrong minima."
    )
    return est, info


def _check_image_matches_camera(path: Path, rgb, cam, rig_path: Path) -> None:
    """Refuse an image the rig's camera did not take: another size, or (in a KITTI object folder) a frame whose
    own calibration file gives the camera other intrinsics. Refining against it would report a correction that
    is only the mismatch."""
    import re

    import numpy as np

    h, w = rgb.shape[:2]
    if (w, h) != (cam.width, cam.height):
        fail(
            f"{path}: the image is {w}x{h} but camera {cam.name!r} of {rig_path} is {cam.width}x{cam.height}; "
            "give images this camera took, with the rig of their own calibration"
        )
    # KITTI object layout: <root>/image_N/<frame>.png beside <root>/calib/<frame>.txt
    own = path.parent.parent / "calib" / (path.stem + ".txt")
    m = re.fullmatch(r"image_(\d)", path.parent.name)
    if m is None or not own.is_file() or own.resolve() == Path(rig_path).resolve():
        return
    from teleview.rig.kitti import kitti_object_rig
    from teleview.rig.model import RigError

    try:
        theirs = kitti_object_rig(own, image_size=(w, h)).camera(f"cam{m.group(1)}")
    except (RigError, KeyError):
        return
    if not np.allclose(theirs.K, cam.K, rtol=1e-6, atol=1e-9):
        fail(
            f"{path}: its own calibration {own} gives fx {theirs.fx:.2f}, cx {theirs.cx:.2f}, cy {theirs.cy:.2f} "
            f"but camera {cam.name!r} of {rig_path} has fx {cam.fx:.2f}, cx {cam.cx:.2f}, cy {cam.cy:.2f}; "
            "give images this camera took, with the rig of their own calibration"
        )


@calib_app.command("lidar")
def lidar(
    rig_path: Path = typer.Argument(
        ..., help="Rig with the camera and the lidar (rig.toml, KITTI calib, ...)."
    ),
    image: list[Path] = typer.Option(..., "--image", help="Camera image(s), one per scan."),
    scan: list[Path] = typer.Option(
        ..., "--scan", help="Lidar scan(s): KITTI .bin (float32 x y z reflectance)."
    ),
    camera: str = typer.Option(..., "--camera", help="Camera name in the rig."),
    lidar_name: str = typer.Option(..., "--lidar", help="Lidar name in the rig."),
    out: Path | None = typer.Option(None, "--out", help="Write the rig with the refined lidar pose here."),
    edge_offset: str = typer.Option(
        "0",
        "--edge-offset",
        help="Where the true edge sits in the gap between a lidar edge's near ray and far ray, as a fraction of "
        "the gap: 0 = the near point (Levinson and Thrun), 0.5 = halfway (right for a thin beam), 0.5 - b/step "
        "for a beam of half-width b; or 'profile' to estimate it with the extrinsics (11 refinements).",
    ),
    restarts: int = typer.Option(
        0,
        "--restarts",
        min=0,
        help="Also refine from N starts 5 cm / 1 deg around the rig's pose and keep the lowest-cost end; prints "
        "each end and the spread of those as cheap as the kept one, the method's repeatability on these frames "
        "(a smaller correction is no evidence of drift).",
    ),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Targetless check/refinement of camera_from_lidar: align lidar depth edges with image edges.

    Prints the edge-alignment score before and after and the correction; with --edge-offset profile, the
    alignment cost of each candidate offset (the lowest is used); with --restarts N, each end's cost and its
    offset from the kept end, and the spread over the ends."""
    import dataclasses

    import numpy as np

    from teleview.calibration.lidar_camera import (
        EdgeFrame,
        pose_difference,
        profile_edge_offset,
        refine_lidar_by_edges,
    )
    from teleview.files import check_output
    from teleview.rig.load import load_rig
    from teleview.rig.model import RigError
    from teleview.sensors.images import read_image_rgb
    from teleview.sensors.kitti import read_velodyne_bin

    if len(image) != len(scan):
        fail(f"{len(image)} --image but {len(scan)} --scan: give one image per scan")
    if out is not None:
        check_output(out, force=force, inputs=[rig_path, *image, *scan])
    offset: float | None = None
    if edge_offset != "profile":
        try:
            offset = float(edge_offset)
        except ValueError:
            offset = math.nan
        if not -1.0 <= offset <= 2.0:
            fail(f"--edge-offset {edge_offset!r}: give a number (-1 to 2; 0 to 1, typically) or 'profile'")
    try:
        rig = load_rig(rig_path)
        cam = rig.camera(camera)
        lid = rig.lidar(lidar_name)
    except (RigError, KeyError) as exc:
        fail(str(exc))
    frames = []
    for ip, sp in zip(image, scan, strict=True):
        rgb = read_image_rgb(ip)
        _check_image_matches_camera(ip, rgb, cam, rig_path)
        points, _ = read_velodyne_bin(sp)
        if not len(points):
            fail(f"{sp}: an empty scan (expected float32 x y z reflectance records)")
        frames.append(EdgeFrame(cam, rgb, points.astype(np.float64)))
    start = rig.camera_from_lidar(camera, lidar_name)
    profiled = offset is None
    try:
        if profiled:
            from rich.console import Console
            from rich.progress import Progress
            from rich.table import Table

            with Progress(transient=True) as bar:
                task = bar.add_task("profiling the edge offset", total=11)
                offset, est, info, rows = profile_edge_offset(
                    frames, start, progress=lambda _row: bar.advance(task)
                )
            table = Table(title="edge-offset profile (lowest cost is used)")
            for col in ("offset", "cost", "correction cm", "correction deg"):
                table.add_column(col, justify="right")
            for r in rows:
                c = np.asarray(r["correction_rad_m"])
                mark = " *" if r["offset"] == offset else ""
                table.add_row(
                    f"{r['offset']:+.3f}{mark}",
                    f"{r['cost']:.1f}",
                    f"{np.linalg.norm(c[3:]) * 100:.2f}",
                    f"{np.degrees(np.linalg.norm(c[:3])):.3f}",
                )
            Console().print(table)
        if restarts:
            est, info = _refine_with_restarts(frames, start, offset, restarts)
        elif not profiled:
            est, info = refine_lidar_by_edges(frames, start, edge_offset=offset)
    except ValueError as exc:
        fail(str(exc))
    dt, dr = pose_difference(est, start)
    typer.echo(
        f"edge score {info['start_score']:.4f} -> {info['final_score']:.4f}; correction {dt * 100:.2f} cm, "
        f"{dr:.3f} deg (edge offset {offset:g})"
    )
    if out is not None:
        from teleview.rig.toml_io import save_rig

        new_lidar = dataclasses.replace(lid, rig_from_lidar=cam.world_from_camera @ est)
        save_rig(dataclasses.replace(rig, lidars={**rig.lidars, lidar_name: new_lidar}), out)
        typer.echo(f"wrote {out}")
