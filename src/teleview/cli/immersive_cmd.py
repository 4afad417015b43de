"""`teleview immersive`: a stereo pair in a browser or headset (WebXR) with depth-aiding AR: the remote driving task,
or any source's stereo pair (`--source`)."""

from __future__ import annotations

from pathlib import Path

import typer

from teleview.cli.console_cmd import allow_host_option
from teleview.cli.errors import fail


def register(app: typer.Typer) -> None:
    app.command("immersive")(immersive)
    # `teleview qoe run`: the study session runs in the immersive mode, so this module adds it to the qoe group
    try:
        from teleview.cli.qoe_cmd import qoe_app
    except ImportError:
        app.command("qoe-run")(qoe_run)
    else:
        qoe_app.command("run")(qoe_run)


def immersive(
    host: str = typer.Option("127.0.0.1", help="Bind address. Anything but loopback requires a token."),
    port: int = typer.Option(8090, min=0, max=65535, help="TCP port (0 = any free port)."),
    token: str = typer.Option(
        None, help="Access token for non-loopback binds (default: generated and printed)."
    ),
    allow_host: list[str] = allow_host_option(),
    source: str = typer.Option(
        None,
        "--source",
        "-s",
        help="Show this source's stereo pair instead of the remote task: sim, kitti:DRIVE (a raw drive: cam2 "
        "and cam3), a .mcap recording, ros2:BAG. The AR marks the nearest obstacle in the machine's path, from "
        "the source's live lidar depth.",
    ),
    pair: str = typer.Option(
        None,
        "--pair",
        metavar="LEFT,RIGHT",
        help="With --source: the two cameras to show (default: the rig's stereo pair, e.g. cam_a,cam_b in the sim).",
    ),
    seed: int = typer.Option(0, help="Seed of the target layout and order."),
    targets: int = typer.Option(5, min=1, help="Targets to touch per attempt."),
    width: int = typer.Option(480, min=64, max=4096, help="Per-eye image width, px."),
    height: int = typer.Option(270, min=64, max=4096, help="Per-eye image height, px."),
    rate_hz: float = typer.Option(
        20.0, "--rate", min=1.0, max=240.0, help="Camera frame rate of the simulated pairs, Hz."
    ),
    duration_s: float = typer.Option(
        0.0, "--duration", min=0.0, help="Stop after this many seconds (0 = until Ctrl-C)."
    ),
) -> None:
    """Drive a toy vehicle to touch targets, seen through an overhead or a ground stereo pair (63 mm baseline)
    painted on per-eye projection spheres, with the A1 target indicator, A2 grid map or A3 XYZ distance drawn
    stereo-correctly. Opens as a desktop preview (side by side or anaglyph) when no headset is present.
    Keys W A S D or arrows (or a gamepad) drive; the vehicle stops when the page goes quiet for 500 ms.

    With --source, the eyes are that source's stereo pair on spheres from its rig's calibration, and the AR
    (A1 ring, A2 map, A3 offsets) marks the nearest obstacle in the machine's path from the live lidar depth."""
    from teleview.cli.errors import require_finite
    from teleview.console.immersive_app import StereoPairError, make_immersive, serve_immersive

    require_finite(duration=duration_s)
    from teleview.console.security import is_loopback, make_token

    if not is_loopback(host) and not token:
        token = make_token()
    if pair is not None and source is None:
        fail("--pair needs --source (the remote task has its own pairs)")
    if source is not None:
        from teleview.cli.sources_cmd import _open

        names = None
        if pair is not None:
            names = tuple(c.strip() for c in pair.split(","))
            if len(names) != 2 or not all(names):
                fail(f"--pair {pair!r}: expected two camera names, LEFT,RIGHT (e.g. cam2,cam3)")
        src = _open(source, None, realtime=True)
        try:
            server = make_immersive(
                source=src,
                pair=names,
                source_name=source,
                host=host,
                port=port,
                token=token,
                allow_hosts=tuple(allow_host or ()),
            )
        except StereoPairError as exc:
            fail(f"{source}: {exc}")
        snap = serve_immersive(
            server,
            duration_s,
            on_url=lambda url: typer.echo(f"teleview immersive ({source}) at {url}  (Ctrl-C to stop)"),
        )
        task = snap["task"]
        typer.echo(
            f"pair {task['pair'][0]},{task['pair'][1]}: {snap['streams'][0]['frames']} stereo frames, "
            f"{task['scans']} depth scans, rejected controls {snap['control_errors']}"
        )
        return
    server = make_immersive(
        seed=seed,
        width=width,
        height=height,
        rate_hz=rate_hz,
        host=host,
        port=port,
        token=token,
        targets=targets,
        allow_hosts=tuple(allow_host or ()),
    )
    snap = serve_immersive(
        server, duration_s, on_url=lambda url: typer.echo(f"teleview immersive at {url}  (Ctrl-C to stop)")
    )
    task = snap["task"]
    typer.echo(
        f"targets reached {task['reached']}/{task['targets']}, rejected controls {snap['control_errors']}"
    )


def qoe_run(
    plan: Path = typer.Argument(..., help="plan CSV written by `teleview qoe plan`"),
    study: Path = typer.Option(..., "--study", "-s", help="the study TOML the plan was made from"),
    participant: str = typer.Option(..., "--participant", "-p", help="participant id in the plan (e.g. P01)"),
    out: Path = typer.Option(Path("data.csv"), "--out", "-o", help="long data table to append to"),
    attempt_limit_s: float = typer.Option(120.0, "--limit", min=5.0, help="seconds per attempt at most"),
    host: str = typer.Option("127.0.0.1", help="Bind address. Anything but loopback requires a token."),
    port: int = typer.Option(8090, min=0, max=65535, help="TCP port."),
    token: str = typer.Option(None, help="Access token for non-loopback binds (default: generated)."),
    allow_host: list[str] = allow_host_option(),
    seed: int = typer.Option(0, help="Seed of the target layout."),
    targets: int = typer.Option(5, min=1, help="Targets per attempt."),
) -> None:
    """Run one participant's study session in the immersive mode: SSQ before, then each planned trial (training
    first) as an attempt at the remote task under its viewpoint and augmentation, the 5-point questions after each
    attempt, SSQ after. Every attempt's implicit metrics (targets reached, time to target, time near target, touch
    error) and every answer are appended to OUT as they happen; `teleview qoe report OUT --study STUDY` analyses it.
    A plan that does not match the study is refused with the reasons."""
    from teleview.console.immersive_app import (
        PlanMismatch,
        load_study_session,
        make_immersive,
        serve_immersive,
    )
    from teleview.console.security import is_loopback, make_token
    from teleview.qoe.plan import StudyError

    try:
        session = load_study_session(study, plan, participant, out, attempt_limit_s)
    except (PlanMismatch, StudyError) as exc:
        fail(str(exc))
    if not is_loopback(host) and not token:
        token = make_token()
    server = make_immersive(
        seed=seed,
        host=host,
        port=port,
        token=token,
        targets=targets,
        session=session,
        allow_hosts=tuple(allow_host or ()),
    )
    snap = serve_immersive(
        server, on_url=lambda url: typer.echo(f"study session for {participant} at {url}  (Ctrl-C to stop)")
    )
    typer.echo(
        f"{out}: {session.sink.rows_written} rows appended; {'complete' if session.done else 'stopped early'}"
    )
    del snap
