"""Rerun inspection: log a source to an .rrd, read it back with Rerun's own reader (rerun.chunk.RrdReader)."""

from __future__ import annotations

import signal
import subprocess
import sys
import time
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from test_mcap import TinySource, tiny_rig

from teleview.sensors import Frame, Scan
from teleview.sources.rerun_log import RerunViewerError, log_source, open_recording, viewer_available

# rerun's ViewDir enum (rerun.datatypes.ViewDir): Up = 1, Down = 2, Right = 3, Left = 4, Forward = 5
FLU = [5, 4, 1]
RDF = [3, 2, 5]


def read_rrd(path: Path) -> dict[str, dict[str, list]]:
    """entity path -> column -> values (static rows under key 'static:<column>'), via Rerun's RRD reader."""
    from rerun.chunk import RrdReader

    out: dict[str, dict[str, list]] = defaultdict(lambda: defaultdict(list))
    for chunk in RrdReader(path).stream():
        batch = chunk.to_record_batch()
        for name in batch.schema.names:
            if name.startswith("rerun.controls"):
                continue
            key = f"static:{name}" if chunk.is_static else name
            out[chunk.entity_path][key].extend(batch.column(name).to_pylist())
    return out


def _disconnect(rec) -> None:
    import rerun as rr

    rr.disconnect(recording=rec)


def test_rrd_holds_rig_images_and_scans_in_their_frames(tmp_path):
    src = TinySource()
    rig = tiny_rig()
    rrd = tmp_path / "tiny.rrd"
    rec, _ = open_recording(rrd)
    stats = log_source(src, rec, jpeg_quality=None)
    _disconnect(rec)
    assert stats.logged == {"cam": 10, "lidar": 5}
    data = read_rrd(rrd)

    assert data["/rig"]["static:ViewCoordinates:xyz"] == [[FLU]]
    # the camera entity: rig_from_camera (Rerun stores Mat3x3 column-major)
    cam_tf = data["/rig/cam"]
    r_cm = np.array(cam_tf["static:Transform3D:mat3x3"][0][0]).reshape(3, 3).T
    np.testing.assert_allclose(r_cm, rig.cameras["cam"].rig_from_camera[:3, :3], atol=1e-7)
    np.testing.assert_allclose(cam_tf["static:Transform3D:translation"][0][0], [0.1, -0.2, 1.5], atol=1e-7)
    image = data["/rig/cam/image"]
    k_cm = np.array(image["static:Pinhole:image_from_camera"][0][0]).reshape(3, 3).T
    np.testing.assert_array_equal(k_cm, rig.camera("cam").K)
    assert image["static:Pinhole:resolution"][0][0] == [64.0, 48.0]
    assert image["static:Pinhole:camera_xyz"][0][0] == RDF
    # the lidar entity: rig_from_lidar and FLU
    lid = data["/rig/lidar"]
    np.testing.assert_allclose(
        np.array(lid["static:Transform3D:mat3x3"][0][0]).reshape(3, 3).T,
        rig.lidars["lidar"].rig_from_lidar[:3, :3],
        atol=1e-7,
    )
    assert lid["static:ViewCoordinates:xyz"] == [[FLU]]

    frames = [s for s in src.listed if isinstance(s, Frame)]
    scans = [s for s in src.listed if isinstance(s, Scan)]
    assert len(image["Image:buffer"]) == len(frames)
    np.testing.assert_array_equal(
        np.frombuffer(bytes(image["Image:buffer"][3][0]), np.uint8).reshape(48, 64, 3), frames[3].image
    )
    # capture time on a timestamp timeline (these times are Unix-epoch ns), exact to the nanosecond
    assert [int(t.value) for t in image["capture_time"]] == [f.capture_ns for f in frames]
    points = data["/rig/lidar/points"]
    assert [int(t.value) for t in points["capture_time"]] == [s.capture_ns for s in scans]
    for row, scan in zip(points["Points3D:positions"], scans, strict=True):
        np.testing.assert_array_equal(np.array(row, np.float32), scan.points)
    colors = np.array(points["Points3D:colors"][0], np.uint32)
    assert colors.shape == (len(scans[0]),)
    # coloured by range: the nearest and the farthest point get different colours
    rng = np.linalg.norm(scans[0].points, axis=1)
    assert colors[np.argmin(rng)] != colors[np.argmax(rng)]


def test_rig_clock_from_zero_gives_a_duration_timeline(tmp_path):
    src = TinySource(n_frames=2)
    src.listed = [
        Frame(s.image, s.camera, s.capture_ns - TinySource().listed[0].capture_ns, s.seq)
        for s in src.listed
        if isinstance(s, Frame)
    ]
    rrd = tmp_path / "zero.rrd"
    rec, _ = open_recording(rrd)
    log_source(src, rec, color_by="intensity")
    _disconnect(rec)
    times = read_rrd(rrd)["/rig/cam/image"]["capture_time"]
    assert [t.value for t in times] == [0, 50_000_000]  # pandas Timedelta in ns


def test_spawn_without_viewer_fails_clearly(monkeypatch):
    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    ok, why = viewer_available()
    assert not ok and ("no display" in why or "not on PATH" in why)
    with pytest.raises(RerunViewerError, match=r"cannot spawn the Rerun viewer: .*--rerun out.rrd"):
        open_recording(spawn=True)


def _teleview(*args: str, env=None, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", *args],
        capture_output=True,
        text=True,
        timeout=timeout,
        env=env,
    )


SIM = "sim:width=160,height=90,columns=128,beams=16,seed=1"


def test_view_cli_writes_rrd_from_sim(tmp_path):
    rrd = tmp_path / "sim.rrd"
    proc = _teleview("view", SIM, "--rerun", str(rrd), "--frames", "6")
    assert proc.returncode == 0, proc.stderr
    assert "logged 6 samples" in proc.stdout
    data = read_rrd(rrd)
    # SimSource order: cam_a, cam_b, lidar at t = 0, then cam_a, cam_b at 40 ms, cam_a at 80 ms
    assert len(data["/rig/cam_a/image"]["EncodedImage:blob"]) == 3
    assert len(data["/rig/cam_b/image"]["EncodedImage:blob"]) == 2
    assert len(data["/rig/lidar/points"]["Points3D:positions"]) == 1
    assert data["/rig/cam_a/image"]["static:Pinhole:resolution"][0][0] == [160.0, 90.0]
    assert "static:Boxes3D:half_sizes" in data["/rig/occluders/boom"]


def test_view_cli_spawn_and_missing_sink_errors(monkeypatch):
    from typer.testing import CliRunner

    from teleview.cli.main import app

    monkeypatch.delenv("DISPLAY", raising=False)
    monkeypatch.delenv("WAYLAND_DISPLAY", raising=False)
    res = CliRunner().invoke(app, ["view", SIM, "--spawn"])
    assert res.exit_code == 2
    assert "cannot spawn the Rerun viewer" in res.stderr and "--rerun out.rrd" in res.stderr
    res = CliRunner().invoke(app, ["view", SIM])
    assert res.exit_code == 2 and "--rerun out.rrd, --spawn" in res.stderr
    res = CliRunner().invoke(app, ["view", SIM, "--rerun", "x.rrd", "--color-by", "height"])
    assert res.exit_code == 2 and "--color-by must be range or intensity" in res.stderr


def test_view_cli_serve_stays_up_until_ctrl_c(tmp_path):
    from socket import socket

    with socket() as s1, socket() as s2:
        s1.bind(("127.0.0.1", 0))
        s2.bind(("127.0.0.1", 0))
        grpc_port, web_port = s1.getsockname()[1], s2.getsockname()[1]
    proc = subprocess.Popen(
        [sys.executable, "-m", "teleview.cli.main", "view", SIM, "--serve", "--frames", "3"]
        + ["--grpc-port", str(grpc_port), "--web-port", str(web_port)],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        line = ""
        deadline = time.monotonic() + 120
        while "logged" not in line and time.monotonic() < deadline:
            line = proc.stdout.readline()
            if not line and proc.poll() is not None:
                break
        assert "logged 3 samples" in line, proc.stderr.read() if proc.poll() is not None else line
        with socket() as probe:  # the gRPC server listens while the command waits
            probe.connect(("127.0.0.1", grpc_port))
        assert proc.poll() is None
        proc.send_signal(signal.SIGINT)
        assert proc.wait(timeout=30) == 0
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
