"""`teleview eval depth`: depth completion measured on real lidar, Middlebury and the sim, beside its baselines.

teleview eval depth                                    # every case, the table, out/eval_depth.json
teleview eval depth --quick                            # one scan of the sequence, a small sim, one timing run
teleview eval depth --data ../shared/data --methods rings,ipbasic,linear
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail

DEFAULT_METHODS = "rings,guided,ipbasic,linear,nearest"


def register(app: typer.Typer) -> None:
    from teleview.cli.views_cmd import eval_app  # the `teleview eval` group

    eval_app.command("depth")(eval_depth)


def eval_depth(
    out: Path = typer.Option(Path("out/eval_depth.json"), "--out", "-o", help="Where to write the JSON."),
    data: Path = typer.Option(
        None, help="The real data folder with kitti/ (default $TELEVIEW_DATA or ../shared/data)."
    ),
    methods: str = typer.Option(
        DEFAULT_METHODS,
        help="Comma-separated: teleview's completions (rings, guided, ipbasic) and the baselines "
        "linear and nearest (scipy griddata).",
    ),
    repeat: int = typer.Option(5, min=1, help="Timed runs of each method per case (the median is reported)."),
    quick: bool = typer.Option(
        False, help="One scan of the lidar sequence, a 640x360 sim and one timed run: a smoke run."
    ),
    no_sim: bool = typer.Option(False, "--no-sim", help="Leave the sim out."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Depth completion on every real source (both KITTI object frames with their images, scans of the KITTI
    raw lidar sequence without an image, and 32-beam versions of each made by keeping every other beam ring),
    the Middlebury motorcycle and the sim. On the lidar, 10 % of the projected points are held out (seed 0) and
    the error is measured there: RMSE, MAE (mm) and the share off by more than 10 %; on Middlebury in disparity
    pixels; on the sim over every pixel of its exact depth. Each case says whether it was used to choose the
    'rings' parameters (tuning) or not (validation). Prints the table and writes JSON. Without --data and without
    the data folder the real cases are left out."""
    names = tuple(m.strip() for m in methods.split(",") if m.strip())
    from teleview.depth import METHODS
    from teleview.evaluation.depth import BASELINES

    known = METHODS + BASELINES
    unknown = [m for m in names if m not in known]
    if not names or unknown:
        fail(
            f"--methods {methods!r}: unknown method {unknown[0] if unknown else '(none)'}; "
            f"expected a comma-separated list of {', '.join(known)}"
        )
    if data is not None and not (data / "kitti" / "object" / "velodyne").is_dir():
        fail(
            f"--data {data}: no KITTI lidar (expected {data / 'kitti' / 'object'} with calib/, image_2/, velodyne/ "
            "and kitti/lidar_sequence, kitti/raw_2011_09_26_calib); give the shared data folder, or leave --data "
            "out to measure Middlebury and the sim only"
        )
    from rich.console import Console

    from teleview.evaluation.depth import evaluate, format_report
    from teleview.files import check_output, write_text

    check_output(out, force=force)
    root = data or Path(os.environ.get("TELEVIEW_DATA", "../shared/data"))
    if data is None and not (root / "kitti" / "object" / "velodyne").is_dir():
        root = None
    console = Console(stderr=True)
    with console.status("measuring") as status:
        result = evaluate(
            root,
            names,
            repeat=1 if quick else repeat,
            sim_size=None if no_sim else ((640, 360) if quick else (1280, 720)),
            sequence_scans=("000000",) if quick else (),
            progress=lambda name: status.update(f"measuring {name}"),
        )
    write_text(out, json.dumps(result, indent=2, default=float))
    typer.echo(format_report(result))
    typer.echo(f"wrote {out}")
