"""`teleview rig import` and `teleview rig export`: rigs to and from the calibration files of ROS and Kalibr.

teleview rig import camchain.yaml --out rig.toml                 a Kalibr camchain (or any rig file) as rig.toml
teleview rig import front.yaml --out rig.toml                    a ROS camera_info YAML: a one-camera rig
teleview rig import front.yaml side.yaml --into rig.toml --out calibrated.toml
                                                                 camera_info intrinsics into a rig's cameras
teleview rig export rig.toml --format kalibr --out camchain.yaml
teleview rig export rig.toml --format camera-info --out infos/   one <camera>.yaml per camera
"""

from __future__ import annotations

from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail

rig_app = typer.Typer(
    help="Rig files to and from ROS camera_info YAML and Kalibr camchain YAML.", no_args_is_help=True
)

EXPORT_FORMATS = ("kalibr", "camera-info")


def register(app: typer.Typer) -> None:
    app.add_typer(rig_app, name="rig")


@rig_app.command("import")
def import_cmd(
    files: list[Path] = typer.Argument(
        ...,
        metavar="FILE...",
        help="Rig files: a Kalibr camchain.yaml, ROS camera_info YAML files, or any rig file teleview reads "
        "(rig.toml, KITTI, OpenCV).",
    ),
    out: Path = typer.Option(..., "--out", "-o", help="The rig.toml to write."),
    into: Path = typer.Option(
        None,
        "--into",
        help="A rig whose cameras take the intrinsics of the camera_info FILEs (matched by the files' "
        "camera_name); its poses and timing are kept.",
    ),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Read a rig from another tool's calibration file and write it as rig.toml."""
    from teleview.files import check_output
    from teleview.rig import save_rig, with_camera_info
    from teleview.rig.load import load_rig, rig_format

    check_output(out, force=force, inputs=[*files, into])
    if into is None:
        if len(files) != 1:
            fail(
                f"{len(files)} files given: several camera_info files go into an existing rig with --into RIG "
                "(a file alone has no extrinsics)"
            )
        rig = load_rig(files[0])
    else:
        for f in files:
            if rig_format(f) != "camera-info":
                fail(f"{f}: --into takes ROS camera_info YAML files (image_width, camera_matrix, ...)")
        rig = with_camera_info(load_rig(into), files)
    save_rig(rig, out)
    typer.echo(f"wrote {out}: rig {rig.name!r} with cameras {', '.join(rig.cameras) or 'none'}")


@rig_app.command("export")
def export_cmd(
    rig_file: Path = typer.Argument(
        ..., metavar="RIG", help="A rig file (rig.toml or any format teleview reads)."
    ),
    fmt: str = typer.Option(..., "--format", "-f", help="kalibr (one camchain.yaml) or camera-info (ROS)."),
    out: Path = typer.Option(
        ...,
        "--out",
        "-o",
        help="The file to write; for camera-info with several cameras a folder, one <camera>.yaml each.",
    ),
    cameras: list[str] = typer.Option(None, "--camera", help="Only these cameras (repeat), in this order."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Write a rig's cameras as a Kalibr camchain or as ROS camera_info YAML files."""
    from teleview.files import check_output, write_text
    from teleview.rig import camera_info_yaml, kalibr_camchain_yaml
    from teleview.rig.load import load_rig

    if fmt not in EXPORT_FORMATS:
        fail(f"--format must be {' or '.join(EXPORT_FORMATS)}, got {fmt!r}")
    rig = load_rig(rig_file)
    names = list(cameras) if cameras else list(rig.cameras)
    missing = [n for n in names if n not in rig.cameras]
    if missing:
        fail(f"--camera {', '.join(missing)}: not in the rig {rig.name!r} (it has {', '.join(rig.cameras)})")
    if not names:
        fail(f"{rig_file}: the rig has no cameras to export")
    if fmt == "kalibr":
        text = kalibr_camchain_yaml(rig, names)
        check_output(out, force=force, inputs=[rig_file])
        write_text(out, text)
        typer.echo(f"wrote {out}: {len(names)} cameras as a Kalibr camchain")
        return
    texts = {n: camera_info_yaml(rig.camera(n)) for n in names}
    if len(names) == 1 and out.suffix.lower() in (".yaml", ".yml"):
        check_output(out, force=force, inputs=[rig_file])
        write_text(out, texts[names[0]])
        typer.echo(f"wrote {out}: camera {names[0]} as ROS camera_info")
        return
    check_output(out, force=force, inputs=[rig_file], folder=True)
    for n, text in texts.items():
        write_text(out / f"{n}.yaml", text)
    typer.echo(f"wrote {len(texts)} ROS camera_info files to {out}: {', '.join(f'{n}.yaml' for n in texts)}")
