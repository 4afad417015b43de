"""`teleview console`: serve any source's views to a browser (or run them headless)."""

from __future__ import annotations

from pathlib import Path

import typer

from teleview.cli.errors import fail, require_finite


def register(app: typer.Typer) -> None:
    app.command("console")(console)


def scan_thread_option():
    """``--scan-thread/--no-scan-thread``, shared by the live console commands."""
    return typer.Option(
        True,
        "--scan-thread/--no-scan-thread",
        help="Live: work on each lidar scan on its own thread, so the derived views follow the cameras with the "
        "last scan that is ready (--no-scan-thread: each view waits for its newest scan's work).",
    )


def allow_host_option():
    """``--allow-host NAME`` (repeatable), shared by every command that serves a page."""
    return typer.Option(
        None,
        "--allow-host",
        metavar="NAME",
        help="A host name the page may be opened at besides the bind address and localhost (a DNS name of this "
        "machine, a proxy in front of it); repeat for several. Requests for any other name are refused.",
    )


def foxglove_option():
    """``--foxglove PORT``, shared by the live console commands."""
    return typer.Option(
        None,
        "--foxglove",
        metavar="PORT",
        min=0,
        max=65535,
        help="Live: also stream to Foxglove (foxglove.dev), the robotics visualisation app, at ws://HOST:PORT "
        "(0 = any free port; printed at start): cameras and derived views as video, the lidar as point clouds, "
        "the rig's frames (/tf) and the console's stats, for Foxglove's 3D, image and plot panels. To watch: "
        "Foxglove app -> Open connection -> Foxglove WebSocket -> the printed URL. It binds --host like the "
        "console, with no access token. Needs the foxglove extra: pip install 'teleview[foxglove]'.",
    )


def check_foxglove(foxglove_port: int | None, host: str) -> None:
    """Before a live command opens its source: the Foxglove SDK is installed (else the one line naming the
    extra), and a warning when the Foxglove server will be reachable beyond this machine without a token."""
    if foxglove_port is None:
        return
    from teleview.cli.errors import warn
    from teleview.console.security import is_loopback
    from teleview.transport.foxglove_live import require_sdk

    require_sdk()
    if not is_loopback(host):
        warn(
            f"--foxglove serves ws://{host}:{foxglove_port or 'PORT'} without an access token (the Foxglove "
            "WebSocket protocol has none): anyone who can reach this address sees the streams"
        )


def console(
    source: str = typer.Option(
        "sim", "--source", "-s", help="What to show: sim, kitti:PATH, a .mcap recording, gst:<description>."
    ),
    host: str = typer.Option("127.0.0.1", help="Bind address. Anything but loopback requires a token."),
    port: int = typer.Option(8080, min=0, max=65535, help="TCP port (0 = any free port)."),
    token: str = typer.Option(
        None, help="Access token for non-loopback binds (default: generated and printed)."
    ),
    allow_host: list[str] = allow_host_option(),
    scan_thread: bool = scan_thread_option(),
    view_rate_hz: float = typer.Option(
        0.0,
        "--view-rate",
        min=0.0,
        help="At most this many derived views per second (0: one for each new frame of the first camera, "
        "as fast as they can be made).",
    ),
    duration_s: float = typer.Option(
        0.0, "--duration", min=0.0, help="Stop after this many seconds (0 = until Ctrl-C)."
    ),
    headless: bool = typer.Option(
        False, "--headless", help="No server: run the pipeline, write views and timing JSON."
    ),
    frames: int = typer.Option(
        25, "--frames", "-n", min=1, help="Headless: frames of the first camera to process."
    ),
    foxglove: int = foxglove_option(),
    out: Path = typer.Option(Path("out/console"), "--out", "-o", help="Headless: output folder."),
    force: bool = typer.Option(
        False,
        "--force",
        help="Headless: write into an output folder that is not empty (its files are replaced).",
    ),
) -> None:
    """The operator console: camera views, lidar and derived views live in a browser, with timing and drops."""
    from teleview.cli.sources_cmd import _open
    from teleview.console.run import run_headless, serve

    require_finite(view_rate=view_rate_hz, duration=duration_s)
    if headless and foxglove is not None:
        fail("--foxglove serves the live console; --headless writes files instead: use one or the other")
    check_foxglove(foxglove, host)
    if headless:
        from teleview.cli.errors import spec_inputs
        from teleview.files import check_output

        check_output(out, force=force, inputs=spec_inputs(source), folder=True)
    src = _open(source, None, realtime=not headless)
    if headless:
        snap = run_headless(src, out, frames)
        if not sum(snap["images_written"].values()):
            fail(
                f"{source}: no frame came through the console's pipeline"
                + (f" ({snap['error']})" if snap.get("error") else "")
                + f"; `teleview info {source}` shows what the source delivers"
            )
        typer.echo(
            f"wrote {sum(snap['images_written'].values())} view images and {out / 'timing.json'} "
            f"({snap['wall_s']:.1f} s)"
        )
        return
    serve(
        src,
        host=host,
        port=port,
        token=token,
        allow_hosts=tuple(allow_host or ()),
        scan_thread=scan_thread,
        view_rate_hz=view_rate_hz,
        duration_s=duration_s,
        on_url=lambda url: typer.echo(f"teleview console at {url}  (Ctrl-C to stop)"),
        foxglove_port=foxglove,
        on_foxglove_url=lambda url: typer.echo(
            f"Foxglove at {url}  (Foxglove app: Open connection -> Foxglove WebSocket)"
        ),
    )
