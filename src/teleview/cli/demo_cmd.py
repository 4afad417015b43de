"""`teleview demo`: the simulated mine drift, live.

With no arguments it runs the simulated rig in real time behind the operator console at http://127.0.0.1:8080
(printed, nothing opened), with live rates in the terminal (and in Rerun with ``--rerun-spawn`` where a viewer
can be spawned, in Foxglove with ``--foxglove PORT``) until Ctrl-C. With ``--headless --frames N --out DIR`` it
runs without any display and writes each camera's frames with the lidar points drawn in, plus ``summary.json``.
"""

from __future__ import annotations

from pathlib import Path

import typer

from teleview.cli.console_cmd import allow_host_option, foxglove_option, scan_thread_option


def register(app: typer.Typer) -> None:
    app.command("demo")(demo)


def demo(
    headless: bool = typer.Option(
        False, "--headless", help="No display: write frames and a JSON summary to --out."
    ),
    frames: int = typer.Option(50, "--frames", "-n", min=1, help="Headless: frames per camera to write."),
    out: Path = typer.Option(Path("out/demo"), "--out", "-o", help="Headless: output folder."),
    force: bool = typer.Option(
        False,
        "--force",
        help="Headless: write into an output folder that is not empty (its files are replaced).",
    ),
    seed: int = typer.Option(0, help="Simulation seed (the scene and all noise are deterministic)."),
    width: int = typer.Option(1280, help="Camera image width in pixels."),
    height: int = typer.Option(720, help="Camera image height in pixels."),
    rerun_spawn: bool = typer.Option(
        False, "--rerun-spawn", help="Live: also log to a spawned Rerun viewer."
    ),
    duration_s: float = typer.Option(
        0.0, "--duration", min=0.0, help="Live: stop after this many seconds (0 = until Ctrl-C)."
    ),
    host: str = typer.Option(
        "127.0.0.1",
        help="Live: console bind address (anything but loopback needs a token). The simulated site and the "
        "display it sends to talk over loopback only, whatever this says.",
    ),
    port: int = typer.Option(8080, min=0, max=65535, help="Live: console port."),
    token: str = typer.Option(
        None, help="Live: console access token (default: generated for non-loopback binds)."
    ),
    allow_host: list[str] = allow_host_option(),
    scan_thread: bool = scan_thread_option(),
    foxglove: int = foxglove_option(),
) -> None:
    """Run the simulated mine drift: two cameras and a 64-beam lidar, with the boom that occludes camera A."""
    from teleview.cli import demo_run
    from teleview.cli.errors import require_finite

    require_finite(duration=duration_s)
    if headless and foxglove is not None:
        from teleview.cli.errors import fail

        fail("--foxglove serves the live demo; --headless writes files instead: use one or the other")

    if headless:
        from teleview.files import check_output

        check_output(out, force=force, folder=True)
        summary = demo_run.run_headless(out, frames=frames, seed=seed, width=width, height=height)
        typer.echo(
            f"wrote {summary['frames_written']} frames from {len(summary['cameras'])} cameras and "
            f"{summary['scans']} lidar scans to {out} ({summary['wall_s']:.1f} s, "
            f"real-time factor {summary['realtime_factor']:.2f})"
        )
    else:
        demo_run.run_live(
            seed=seed,
            width=width,
            height=height,
            rerun_spawn=rerun_spawn,
            duration_s=duration_s,
            host=host,
            port=port,
            token=token,
            allow_hosts=tuple(allow_host or ()),
            scan_thread=scan_thread,
            foxglove_port=foxglove,
        )
