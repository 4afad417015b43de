"""`teleview render` (the view pipeline over any source, to files) and `teleview eval views` (the view stages measured
against ground truth and baselines)."""

from __future__ import annotations

import json
from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail, spec_inputs

eval_app = typer.Typer(
    help="Measure teleview's stages against ground truth and baselines.", no_args_is_help=True
)


def register(app: typer.Typer) -> None:
    app.command("render")(render)
    app.add_typer(eval_app, name="eval")


def render(
    source: str = typer.Argument(
        ..., help="sim[:key=value,...], kitti:PATH, a .mcap recording, gst:<description>."
    ),
    out: Path = typer.Option(Path("out/render"), "--out", "-o", help="Output folder."),
    frames: int = typer.Option(25, "--frames", "-n", min=1, help="Frames of the augmented camera to render."),
    completion: str = typer.Option(
        "guided",
        help="Depth completion: guided (colour-guided, the default), rings (in the lidar's beam rings, best "
        "on sparse real scans; see teleview eval depth) or ipbasic (the IP-Basic baseline).",
    ),
    force: bool = typer.Option(False, "--force", help="Write into an output folder that is not empty."),
) -> None:
    """Run the view pipeline (temporal filter, projection, pierce-through removal, depth completion, occluder
    removal, novel views) on SOURCE and write, per frame, the augmented view, the novel views and camera A's depth
    (PNG, depth also as 16-bit millimetres) plus timing.json with per-stage milliseconds. A source whose frames
    carry their own calibration (KITTI object frames) is rendered with each frame's own rig and size."""

    import cv2
    import numpy as np
    from rich.progress import Progress

    from teleview.cli.sources_cmd import _open
    from teleview.depth.completion import METHODS
    from teleview.files import check_output, write_text
    from teleview.sensors import Frame, LatestFrames
    from teleview.views import PipelineConfig, StageReport, ViewPipeline, tune_allocator
    from teleview.views.overlay import colourise_depth

    if completion not in METHODS:
        fail(f"--completion must be one of {', '.join(METHODS)}, got {completion!r}")
    check_output(out, force=force, inputs=spec_inputs(source), folder=True)
    tune_allocator()
    src = _open(source, None, realtime=False)
    if not src.rig.lidars or len(src.rig.cameras) < 1:
        raise typer.BadParameter(f"{source}: the view pipeline needs a rig with a lidar and a camera")
    pipe = ViewPipeline(src.rig, PipelineConfig(completion=completion))
    out.mkdir(parents=True, exist_ok=True)
    latest = LatestFrames()
    pending: Frame | None = None  # camera A's newest frame, rendered once every sample of its instant is in
    report = StageReport()
    done = 0

    def emit() -> None:
        nonlocal done
        r = pipe.process(latest.frames, latest.take_scan())
        report.add_result(r)
        stem = f"{done:05d}"
        if r.augmented is not None:
            cv2.imwrite(str(out / f"augmented_{stem}.png"), cv2.cvtColor(r.augmented, cv2.COLOR_RGB2BGR))
        for name, img in r.novel.items():
            cv2.imwrite(str(out / f"novel_{name}_{stem}.png"), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
        depth = r.depths.get(pipe.camera_a)
        if depth is not None:
            cv2.imwrite(
                str(out / f"depth_{stem}.png"), cv2.cvtColor(colourise_depth(depth), cv2.COLOR_RGB2BGR)
            )
            cv2.imwrite(str(out / f"depth_mm_{stem}.png"), np.clip(depth * 1000, 0, 65535).astype(np.uint16))
        done += 1
        progress.advance(task)

    with Progress() as progress, src:
        task = progress.add_task("rendering", total=frames)
        for sample in src:
            if pending is not None and sample.capture_ns > pending.capture_ns:
                emit()  # the other cameras' frames (and a scan) of camera A's instant have all arrived
                pending = None
                if done >= frames:
                    break
            latest.add(sample)
            if isinstance(sample, Frame) and sample.camera == pipe.camera_a:
                pending = sample
        if pending is not None and done < frames:  # the source's last instant
            emit()
    summary = {
        "source": source,
        "frames": done,
        "completion": completion,
        "stage_ms_median": report.median_ms(),
        "flags": dict(report.flag_kinds),
    }
    write_text(out / "timing.json", json.dumps(summary, indent=2))
    if done == 0:
        got = ", ".join(f"{n} {c}" for n, c in latest.delivered.items() if n in src.rig.cameras) or "none"
        fail(
            f"{source}: rendered 0 frames: the source ended without a frame of camera {pipe.camera_a}, the camera "
            f"the views are made for (frames it delivered: {got}); check it with 'teleview info {source}'"
        )
    total = summary["stage_ms_median"]["total"]
    flags = summary["flags"] or "none"
    typer.echo(f"rendered {done} frames to {out} (median {total:.1f} ms per frame; flags {flags})")


@eval_app.command("views")
def eval_views(
    out: Path = typer.Option(Path("out/eval_views.json"), "--out", "-o", help="Where to write the JSON."),
    data: Path = typer.Option(None, help="The real data folder (default $TELEVIEW_DATA or ../shared/data)."),
    quick: bool = typer.Option(False, help="A smaller sim and fewer frames: a smoke run in about a minute."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """The view stages measured: depth completion (guided vs IP-Basic on Middlebury and KITTI), the temporal
    filter on the sim, occluder removal and novel views against the sim's exact renders, the motorcycle warp, and
    the pipeline's speed beside the thesis's 50 ms / 37 ms. Prints the table and writes JSON. Without --data and
    without the data folder the KITTI measurement is left out; a --data folder without KITTI object frames is an
    error."""
    import os

    from rich.console import Console

    from teleview.evaluation.views import format_table, run_all
    from teleview.files import check_output, write_text

    check_output(out, force=force)
    if data is not None and not (data / "kitti" / "object" / "calib").is_dir():
        fail(
            f"--data {data}: no KITTI object frames (expected {data / 'kitti' / 'object'} with calib/, image_2/, "
            "velodyne/); give the shared data folder, or leave --data out to skip the KITTI measurement"
        )
    root = data or Path(os.environ.get("TELEVIEW_DATA", "../shared/data"))
    with Console().status("measuring (minutes at full size; --quick for a smoke run)"):
        result = run_all(root if root.exists() else None, quick=quick)
    write_text(out, json.dumps(result, indent=2, default=float))
    typer.echo(format_table(result))
    typer.echo(f"wrote {out}")
