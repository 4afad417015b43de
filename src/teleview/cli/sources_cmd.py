"""`teleview record`, `teleview info` and `teleview view`: any source to MCAP, its rig and rates, and Rerun.

SOURCE is a spec string (teleview.sources.open_source):

  sim[:key=value,...]         the simulated mine drift (keys: seed, duration, realtime, width, height, fps,
                              cameras, lidar, beams, columns, lidar_hz, boom)
  kitti:PATH                  a KITTI object root or raw drive folder (raw: kitti:DRIVE,calib=DIR)
  rec.mcap | mcap:PATH        a teleview MCAP recording
  ros2:PATH | bag.db3         a ROS 2 bag (its folder, or one .db3 or .mcap file)
  gst:<description>           a live GStreamer camera (gst:videotestsrc pattern=ball, gst:v4l2src device=/dev/video0)
"""

from __future__ import annotations

import signal
import time
from contextlib import contextmanager
from pathlib import Path

import typer

from teleview.cli.errors import FORCE_HELP, fail, spec_inputs, warn

SOURCE_HELP = (
    "What to read: sim[:key=value,...], kitti:PATH, PATH.mcap (or mcap:PATH), ros2:BAG (a ROS 2 bag folder, "
    ".db3 or .mcap), gst:<GStreamer source description>."
)
RIG_HELP = (
    "Rig file (rig.toml, KITTI, OpenCV, ROS camera_info or Kalibr camchain) replacing the source's rig "
    "(mcap, ros2 and gst sources)."
)


def register(app: typer.Typer) -> None:
    app.command("record")(record_cmd)
    app.command("info")(info_cmd)
    app.command("view")(view_cmd)


class _Stop:
    """Ctrl-C sets a flag the loops poll, so files are closed properly (a second Ctrl-C interrupts at once)."""

    def __init__(self) -> None:
        self.requested = False

    def __call__(self) -> bool:
        return self.requested


@contextmanager
def _ctrl_c():
    stop = _Stop()
    previous = signal.getsignal(signal.SIGINT)

    def handler(signum, frame):
        if stop.requested:
            signal.signal(signal.SIGINT, previous)
            raise KeyboardInterrupt
        stop.requested = True

    try:
        signal.signal(signal.SIGINT, handler)
    except ValueError:  # not the main thread
        pass
    try:
        yield stop
    finally:
        try:
            signal.signal(signal.SIGINT, previous)
        except ValueError:
            pass


def _open(spec: str, rig: Path | None, realtime: bool | None = None, camera: str | None = None):
    """Open a source; user errors become a one-line message and exit code 2."""
    from teleview.rig import RigError
    from teleview.sensors.mcap_io import McapError
    from teleview.sources import SourceSpecError, open_source
    from teleview.transport.gst_source import GstSourceError

    try:
        src = open_source(spec, rig=rig, realtime=realtime, camera=camera)
    except (SourceSpecError, McapError, RigError, GstSourceError, ValueError) as exc:
        fail(str(exc))
    ends = getattr(src, "drive_ends_ns", None)
    if ends is not None:
        typer.echo(
            f"{spec}: the machine reaches the drift's end or a wall after {ends / 1e9:.1f} s; the source ends there",
            err=True,
        )
    mismatch = getattr(src, "rig_mismatch", None)
    if rig is not None and callable(mismatch) and (differences := mismatch()):
        warn(f"--rig {rig} does not match the recording {spec}: {'; '.join(differences)}")
    return src


def _ego_motion_text(src) -> str:
    """Where a view pipeline on this source gets the rig's motion from."""
    stream = getattr(src, "pose_stream", None)
    if stream:
        rate = getattr(src, "POSE_RATE_HZ", None)
        ends = getattr(src, "drive_ends_ns", None)
        return (
            f"the source's pose stream ({stream}{f', {rate:g} Hz' if rate else ''}): the console moves each scan's "
            "points to the frames' time" + (f"; the drive ends after {ends / 1e9:.1f} s" if ends is not None else "")
        )
    return "none (the rig is taken as standing; the console compensates no motion)"


def _limits_text(duration_s: float | None, frames: int | None) -> str:
    if frames is not None:
        return f"{frames} samples"
    if duration_s is not None:
        return f"{duration_s:g} s"
    return "until the source ends or Ctrl-C"


# -- record ----------------------------------------------------------------------------------------------------
def _warm_up_encoders() -> None:
    import cv2  # noqa: F401
    import zstandard  # noqa: F401
    from scipy.spatial.transform import Rotation  # noqa: F401

    from teleview.rig import toml_io  # noqa: F401
    from teleview.sensors import mcap_io

    mcap_io._pb()


def _checked_h264_encoder(factory):
    """``factory`` after one test frame, so a machine without GStreamer's x264 fails before the recording starts."""
    import numpy as np

    from teleview.transport.gst import TransportError

    try:
        enc = factory(64, 64, 25.0)
        enc.encode(np.zeros((64, 64, 3), np.uint8), 0)
        enc.close()
    except (TransportError, ImportError, ValueError) as exc:
        fail(f"--video h264: the H.264 encoder does not start here: {exc}")
    return factory


def record_cmd(
    source: str = typer.Argument(..., metavar="SOURCE", help=SOURCE_HELP),
    out: Path = typer.Option(..., "--out", "-o", help="The MCAP file to write."),
    duration_s: float = typer.Option(
        None, "--duration", min=0.0, help="Stop after this many seconds of capture time."
    ),
    frames: int = typer.Option(
        None, "--frames", "-n", min=1, help="Stop after N samples (frames and scans together)."
    ),
    rig: Path = typer.Option(None, "--rig", help=RIG_HELP),
    video: str = typer.Option(
        None,
        "--video",
        help="How images are stored: jpeg (one JPEG per frame, the default), png (lossless) or h264 (one "
        "H.264 stream per camera, Foxglove CompressedVideo: 29 times smaller than jpeg at a higher PSNR on the "
        "simulated cameras; needs GStreamer's x264 encoder to record and its H.264 decoder to replay).",
    ),
    image_format: str = typer.Option(None, "--image-format", hidden=True, help="The former name of --video."),
    jpeg_quality: int = typer.Option(90, "--jpeg-quality", min=1, max=100, help="JPEG quality."),
    h264_quantizer: int = typer.Option(
        None,
        "--h264-quality",
        min=0,
        max=50,
        help="h264: x264's constant quality, 0 (lossless) to 50, lower is better and larger (default 23: the "
        "PSNR of JPEG quality 90 on the KITTI frames).",
    ),
    realtime: bool = typer.Option(False, "--realtime", help="Pace sim and mcap sources to the wall clock."),
    camera: str = typer.Option(None, "--camera", help="gst: the camera's name in the rig."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Record SOURCE to an MCAP file (Foxglove schemas; opens in Foxglove and Rerun).

    Images are stored compressed (a JPEG per frame, or with --video h264 one H.264 stream per camera), scans as
    point clouds with per-point time, intensity, beam and column, and the rig as rig.toml inside the file. Every sample is flushed as it is written: a recording cut off by a crash
    replays up to its last complete sample. Ctrl-C stops and closes the file properly. An existing file is
    replaced only with --force, and only once the new recording is complete.
    """
    from rich.console import Console
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    from teleview.sensors.mcap_io import McapError, record

    if video is not None and image_format is not None and video != image_format:
        fail(f"give --video only (--image-format {image_format} is its former name)")
    option = "--video" if video is not None else "--image-format"
    image_format = video or image_format or "jpeg"
    if image_format not in ("jpeg", "png", "h264"):
        fail(f"{option} must be jpeg, png or h264, got {image_format!r}")
    if h264_quantizer is not None and image_format != "h264":
        fail("--h264-quality applies to --video h264 only")
    codec = {}
    if image_format == "h264":
        from teleview.sources.video import DEFAULT_QUANTIZER, h264_encoder

        quantizer = DEFAULT_QUANTIZER if h264_quantizer is None else h264_quantizer
        codec["video_encoder"] = _checked_h264_encoder(h264_encoder(quantizer))
    if duration_s is not None and frames is not None:
        fail("give --duration or --frames, not both")
    from teleview.files import check_output

    check_output(out, force=force, inputs=[*spec_inputs(source), rig])
    console = Console(stderr=True)
    _warm_up_encoders()  # before a live source starts, so its first frames are not dropped while modules load
    src = _open(source, rig, realtime=realtime, camera=camera)
    total = frames if frames is not None else (duration_s if duration_s is not None else None)
    columns = [
        TextColumn("[bold]recording[/] {task.fields[what]}"),
        BarColumn(),
        TextColumn("{task.fields[counts]}"),
        TimeElapsedColumn(),
    ]
    t_wall = time.perf_counter()
    with src, _ctrl_c() as stop, Progress(*columns, console=console, transient=False) as progress:
        task = progress.add_task("record", total=total, what=_limits_text(duration_s, frames), counts="")

        def on_sample(sample, stats) -> None:
            done = stats.total if frames is not None else stats.span_s
            wall = time.perf_counter() - t_wall
            counts = " ".join(f"{k}:{v}" for k, v in sorted(stats.samples.items()))
            rate = stats.total / wall if wall > 0 else 0.0
            progress.update(
                task, completed=done, counts=f"{counts}  {stats.bytes_written / 1e6:.1f} MB  {rate:.0f}/s"
            )

        try:
            stats = record(
                src,
                out,
                max_samples=frames,
                duration_s=duration_s,
                on_sample=on_sample,
                should_stop=stop,
                image_format=image_format,
                jpeg_quality=jpeg_quality,
                **codec,
            )
        except (McapError, OSError) as exc:
            fail(str(exc))
    per = ", ".join(f"{k} {v}" for k, v in sorted(stats.samples.items())) or "nothing"
    extra = f", {stats.dropped} frames dropped by the source" if stats.dropped else ""
    typer.echo(
        f"wrote {out}: {stats.total} samples ({per}), {stats.bytes_written / 1e6:.2f} MB, "
        f"{stats.span_s:.2f} s of capture time in {stats.wall_s:.2f} s{extra}"
    )


# -- info --------------------------------------------------------------------------------------------------------
def _rig_tables(rig):
    from rich.table import Table

    from teleview.geometry import rpy_deg_from_rotation

    tables = []
    cams = Table(title=f"rig {rig.name!r}: cameras", title_justify="left")
    for col in (
        "camera",
        "size px",
        "fx fy px",
        "cx cy px",
        "distortion",
        "position m (rig)",
        "rpy deg",
        "rate Hz",
        "offset ns",
    ):
        cams.add_column(col)
    for name, spec in rig.cameras.items():
        c = spec.model
        t = spec.rig_from_camera
        dist = "none" if not c.has_distortion else f"{c.model} " + " ".join(f"{v:.4g}" for v in c.dist)
        rpy = " ".join(f"{v:.2f}" for v in rpy_deg_from_rotation(t[:3, :3]))
        cams.add_row(
            name,
            f"{c.width}x{c.height}",
            f"{c.fx:.2f} {c.fy:.2f}",
            f"{c.cx:.2f} {c.cy:.2f}",
            dist,
            " ".join(f"{v:.3f}" for v in t[:3, 3]),
            rpy,
            f"{spec.rate_hz:g}",
            str(spec.clock_offset_ns),
        )
    tables.append(cams)
    if rig.lidars:
        lid = Table(title="lidars", title_justify="left")
        for col in (
            "lidar",
            "beams x columns",
            "vertical fov deg",
            "max range m",
            "position m (rig)",
            "rpy deg",
            "rate Hz",
            "offset ns",
        ):
            lid.add_column(col)
        for name, spec in rig.lidars.items():
            t = spec.rig_from_lidar
            fov = (
                "?"
                if spec.vertical_fov_deg is None
                else f"{spec.vertical_fov_deg[0]:g} to {spec.vertical_fov_deg[1]:g}"
            )
            lid.add_row(
                name,
                f"{spec.beams or '?'} x {spec.columns or '?'}",
                fov,
                "?" if spec.max_range_m is None else f"{spec.max_range_m:g}",
                " ".join(f"{v:.3f}" for v in t[:3, 3]),
                " ".join(f"{v:.2f}" for v in rpy_deg_from_rotation(t[:3, :3])),
                f"{spec.rate_hz:g}",
                str(spec.clock_offset_ns),
            )
        tables.append(lid)
    if rig.occluders:
        occ = Table(title="occluders", title_justify="left")
        for col in ("box", "size m", "centre m (rig)"):
            occ.add_column(col)
        for name, box in rig.occluders.items():
            occ.add_row(
                name,
                " x ".join(f"{s:g}" for s in box.size_m),
                " ".join(f"{v:.3f}" for v in box.rig_from_box[:3, 3]),
            )
        tables.append(occ)
    return tables


def measure_rates(src, *, samples: int, seconds: float, should_stop=None) -> dict[str, dict]:
    """Read until every stream has ``samples`` samples or ``seconds`` of wall time pass. Per stream: the count,
    the rate measured on capture time ((n - 1) / span), and the delivery rate on the wall clock."""
    names = [s.name for s in src.streams()]
    times: dict[str, list[int]] = {n: [] for n in names}
    arrivals: dict[str, list[float]] = {n: [] for n in names}
    start = time.perf_counter()
    t0 = None  # the window starts at the first sample (start-up and JIT warm-up excluded), 30 s to get one

    def done() -> bool:
        now = time.perf_counter()
        if (t0 is None and now - start > seconds + 30.0) or (t0 is not None and now - t0 >= seconds):
            return True
        if should_stop is not None and should_stop():
            return True
        return bool(names) and all(len(times[n]) >= samples for n in names)

    for sample in src.samples(should_stop=done, read_timeout_s=0.5):
        if t0 is None:
            t0 = time.perf_counter()
        times.setdefault(sample.sensor, []).append(sample.capture_ns)
        arrivals.setdefault(sample.sensor, []).append(time.perf_counter())
    out = {}
    for name, ts in times.items():
        n = len(ts)
        span = (max(ts) - min(ts)) / 1e9 if n > 1 else 0.0
        wall = arrivals[name][-1] - arrivals[name][0] if n > 1 else 0.0
        out[name] = {
            "count": n,
            "capture_rate_hz": (n - 1) / span if span > 0 else None,
            "delivery_rate_hz": (n - 1) / wall if wall > 0 else None,
        }
    return out


def info_cmd(
    source: str = typer.Argument(..., metavar="SOURCE", help=SOURCE_HELP),
    samples: int = typer.Option(
        10, "--samples", "-n", min=0, help="Read this many samples per stream to measure rates."
    ),
    seconds: float = typer.Option(
        5.0, "--seconds", min=0.0, help="...or read for at most this many seconds."
    ),
    rig: Path = typer.Option(None, "--rig", help=RIG_HELP),
    camera: str = typer.Option(None, "--camera", help="gst: the camera's name in the rig."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace sim and mcap sources to the wall clock."),
) -> None:
    """Print SOURCE's rig (cameras with intrinsics and pose, lidars, occluders) and each stream's rates.

    The nominal rate comes from the rig; the measured one from the capture times of the first samples read
    (-n per stream, at most --seconds); the delivery rate is how fast they arrived here.
    """
    from rich.console import Console
    from rich.table import Table

    console = Console()
    if not console.is_terminal:
        console = Console(width=140)  # piped output: wide enough for the rig tables
    src = _open(source, rig, realtime=realtime, camera=camera)
    with src, _ctrl_c() as stop:
        for table in _rig_tables(src.rig):
            console.print(table)
        if getattr(src, "calibrated", True) is False:
            console.print(
                "[yellow]camera intrinsics are nominal (uncalibrated); pass --rig for a calibration[/]"
            )
        streams = src.streams()
        measured = measure_rates(src, samples=samples, seconds=seconds, should_stop=stop) if samples else {}
        rates = Table(title="streams", title_justify="left")
        for col in (
            "stream",
            "kind",
            "nominal Hz",
            "measured Hz (capture time)",
            "delivered Hz (wall)",
            "samples read",
        ):
            rates.add_column(col)
        for s in streams:
            m = measured.get(s.name, {})

            def fmt(v):
                return "-" if v is None else f"{v:.2f}"

            rates.add_row(
                s.name,
                s.kind,
                f"{s.rate_hz:g}",
                fmt(m.get("capture_rate_hz")),
                fmt(m.get("delivery_rate_hz")),
                str(m.get("count", 0)),
            )
        console.print(rates)
        console.print(f"ego-motion: {_ego_motion_text(src)}", highlight=False)
        report = getattr(src, "report", None)
        if report is not None and hasattr(report, "summary"):
            console.print(report.summary(), highlight=False)
        dropped = getattr(src, "dropped", None)
        if dropped:
            console.print(f"{dropped} frames dropped by the source while reading")


# -- view --------------------------------------------------------------------------------------------------------
def view_cmd(
    source: str = typer.Argument(..., metavar="SOURCE", help=SOURCE_HELP),
    rerun_file: Path = typer.Option(None, "--rerun", help="Write an .rrd file (open it with `rerun FILE`)."),
    spawn: bool = typer.Option(False, "--spawn", help="Start a native Rerun viewer and stream to it."),
    serve: bool = typer.Option(False, "--serve", help="Serve over gRPC (and a web viewer) until Ctrl-C."),
    grpc_port: int = typer.Option(9876, "--grpc-port", help="Port of the spawned viewer or the gRPC server."),
    web_port: int = typer.Option(9090, "--web-port", help="--serve: port of the web viewer."),
    bind: str = typer.Option(
        "127.0.0.1", "--bind", help="--serve: address to listen on (0.0.0.0: all interfaces)."
    ),
    duration_s: float = typer.Option(
        None, "--duration", min=0.0, help="Stop after this many seconds of capture time."
    ),
    frames: int = typer.Option(
        None, "--frames", "-n", min=1, help="Stop after N samples (frames and scans together)."
    ),
    color_by: str = typer.Option("range", "--color-by", help="Colour lidar points by range or intensity."),
    max_range_m: float = typer.Option(40.0, "--max-range", help="Range (m) at the top of the colour map."),
    rig: Path = typer.Option(None, "--rig", help=RIG_HELP),
    camera: str = typer.Option(None, "--camera", help="gst: the camera's name in the rig."),
    realtime: bool = typer.Option(False, "--realtime", help="Pace sim and mcap sources to the wall clock."),
    force: bool = typer.Option(False, "--force", help=FORCE_HELP),
) -> None:
    """Look at SOURCE in Rerun: the rig (pinholes, transforms), images and scans in their frames, on a
    capture-time timeline. Cameras are RDF (x right, y down, z forward), the rig and lidars FLU (z up)."""
    from rich.console import Console
    from rich.progress import Progress, SpinnerColumn, TextColumn, TimeElapsedColumn

    from teleview.sources.rerun_log import RerunViewerError, log_source, open_recording

    if not (rerun_file or spawn or serve):
        fail("choose where to send it: --rerun out.rrd, --spawn (a native viewer) or --serve")
    if color_by not in ("range", "intensity"):
        fail(f"--color-by must be range or intensity, got {color_by!r}")
    if duration_s is not None and frames is not None:
        fail("give --duration or --frames, not both")
    if rerun_file is not None:
        from teleview.files import check_output

        check_output(rerun_file, force=force, inputs=[*spec_inputs(source), rig], option="--rerun")
    console = Console(stderr=True)
    try:
        rec, url = open_recording(
            rerun_file,
            spawn=spawn,
            serve=serve,
            grpc_port=grpc_port,
            web_port=web_port if serve else None,
            bind_ip=bind,
        )
    except RerunViewerError as exc:
        fail(str(exc))
    if url:
        console.print(
            f"serving at {url} (web viewer: http://127.0.0.1:{web_port}); Ctrl-C to stop", highlight=False
        )
    src = _open(source, rig, realtime=realtime, camera=camera)
    with src, _ctrl_c() as stop:
        with Progress(
            SpinnerColumn(),
            TextColumn("[bold]logging to Rerun[/] {task.fields[counts]}"),
            TimeElapsedColumn(),
            console=console,
        ) as progress:
            task = progress.add_task("view", counts="")

            def on_sample(sample, stats) -> None:
                progress.update(task, counts=" ".join(f"{k}:{v}" for k, v in sorted(stats.logged.items())))

            stats = log_source(
                src,
                rec,
                max_samples=frames,
                duration_s=duration_s,
                on_sample=on_sample,
                should_stop=stop,
                color_by=color_by,
                max_range_m=max_range_m,
            )
        per = ", ".join(f"{k} {v}" for k, v in sorted(stats.logged.items())) or "nothing"
        where = ", ".join(
            x for x in (str(rerun_file) if rerun_file else "", "viewer" if spawn else "", url or "") if x
        )
        typer.echo(f"logged {stats.total} samples ({per}) to {where}")
        if serve:
            while not stop():
                time.sleep(0.2)
    import rerun as rr

    rr.disconnect(recording=rec)
