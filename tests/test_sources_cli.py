"""open_source spec strings and the `teleview record` / `teleview info` commands, run as a user runs them."""

from __future__ import annotations

import shutil
import signal
import subprocess
import sys
import time

import cv2
import numpy as np
import pytest
from test_mcap import assert_same, tiny_rig

from teleview.sensors import Frame, Scan
from teleview.sensors.mcap_io import McapSource
from teleview.sources import SourceSpecError, open_source
from teleview.transport.gst_source import GstSourceError

SIM = "sim:width=160,height=90,columns=128,beams=16,seed=2"
BALL = "gst:videotestsrc pattern=ball ! video/x-raw,width=160,height=120,framerate=30/1"


def _teleview(*args: str, timeout=240) -> subprocess.CompletedProcess:
    return subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", *args], capture_output=True, text=True, timeout=timeout
    )


# -- open_source --------------------------------------------------------------------------------------------------
def test_sim_spec_options_reach_the_simulator():
    from teleview.sim import SimConfig, SimSource

    src = open_source(
        "sim:seed=4,width=320,height=180,fps=12.5,cameras=cam_a,columns=256,beams=8,lidar_hz=5,boom=off,duration=0.5"
    )
    assert isinstance(src, SimSource)
    assert src.cfg.seed == 4 and src.duration_s == 0.5
    assert list(src.rig.cameras) == ["cam_a"] and src.rig.occluders == {}
    cam = src.rig.camera("cam_a")
    # SimConfig.with_camera_size scales the focal length with the width: 700 px * 320 / 1280 (sim default fx_px)
    assert (cam.width, cam.height) == (320, 180)
    assert cam.fx == pytest.approx(SimConfig().cameras[0].fx_px * 320 / 1280)
    assert src.rig.cameras["cam_a"].rate_hz == 12.5
    lidar = src.rig.lidars["lidar"]
    assert (lidar.beams, lidar.columns, lidar.rate_hz) == (8, 256, 5.0)
    assert open_source("sim:lidar=off,width=64,height=36").rig.lidars == {}


@pytest.mark.parametrize(
    ("spec", "message"),
    [
        ("", "empty source spec; accepted forms"),
        ("bogus:thing", r"unknown source 'bogus:thing'; accepted forms:\n  sim\[:key=value"),
        ("recording.bag", r"(?s)unknown source 'recording.bag'.*PATH.mcap  or  mcap:PATH"),
        ("sim:sed=3", r"unknown sim option 'sed' \(did you mean 'seed'\?\)"),
        ("sim:seed", "sim option 'seed': expected key=value"),
        ("sim:seed=x", r"sim option seed='x': expected an integer"),
        ("sim:width=640", "width and height go together"),
        ("sim:boom=maybe", r"sim option boom='maybe': expected true/false"),
        ("sim:cameras=cam_z", r"no camera \['cam_z'\]; the sim has \['cam_a', 'cam_b'\]"),
        ("sim:lidar=off,columns=64", "need the lidar"),
        ("kitti:", "kitti: needs a folder"),
        ("kitti:/no/such/folder", r"kitti:/no/such/folder: no such folder"),
        ("mcap:/no/such.mcap", r"/no/such.mcap: no such MCAP recording"),
        ("/no/such.mcap", r"/no/such.mcap: no such MCAP recording"),
        ("gst:", "gst: needs a GStreamer source description"),
    ],
)
def test_bad_specs_are_clear(spec, message):
    with pytest.raises(SourceSpecError, match=message):
        open_source(spec)


def test_kitti_folder_of_wrong_layout(tmp_path):
    with pytest.raises(SourceSpecError, match=r"neither a KITTI object root .* nor a raw drive folder"):
        open_source(f"kitti:{tmp_path}")
    (tmp_path / "image_02").mkdir()
    with pytest.raises(SourceSpecError, match=r"a raw drive, but .*calib_cam_to_cam.txt does not exist"):
        open_source(f"kitti:{tmp_path}")


def test_rig_override_only_where_it_makes_sense(tmp_path):
    from teleview.rig.toml_io import save_rig

    rig_file = save_rig(tiny_rig(), tmp_path / "rig.toml")
    with pytest.raises(SourceSpecError, match="--rig does not apply to sim"):
        open_source("sim", rig=rig_file)
    with pytest.raises(SourceSpecError, match="--rig does not apply to kitti"):
        open_source(f"kitti:{tmp_path}", rig=rig_file)
    with pytest.raises(GstSourceError, match=r"delivers 160x120 but camera 'cam'.*64x48"):
        open_source(BALL, rig=rig_file)  # the rig's only camera names the gst camera


def test_gst_spec_opens_a_live_camera():
    with open_source(BALL, camera="front") as src:
        f = src.read(timeout_s=5.0)
    assert f.camera == "front" and f.image.shape == (120, 160, 3)
    with pytest.raises(GstSourceError, match=r"'nosuchsrc'.*could not be built"):
        open_source("gst:nosuchsrc")


@pytest.mark.data
def test_kitti_object_spec_and_recording_replays_real_frames_exactly(data_dir, tmp_path):
    root = data_dir / "kitti" / "object"
    direct = list(open_source(f"kitti:{root}"))
    assert {type(s) for s in direct} == {Frame, Scan} and len(direct) == 4
    out = tmp_path / "kitti.mcap"
    proc = _teleview("record", f"kitti:{root}", "--out", str(out), "--image-format", "png")
    assert proc.returncode == 0, proc.stderr
    assert "wrote" in proc.stdout and "4 samples (cam2 2, velodyne 2)" in proc.stdout
    with open_source(str(out)) as replay:
        got = list(replay)
        # the rig holds the sensors the source delivers: the folder has image_2 only
        assert set(replay.rig.cameras) == {"cam2"} and set(replay.rig.lidars) == {"velodyne"}
        np.testing.assert_array_equal(
            replay.rig.camera("cam2").K, open_source(f"kitti:{root}").rig.camera("cam2").K
        )
    for a, b in zip(direct, got, strict=True):
        assert_same(a, b)
    # the image itself, against OpenCV reading KITTI's PNG (BGR to RGB)
    png = cv2.cvtColor(cv2.imread(str(root / "image_2" / "000000.png")), cv2.COLOR_BGR2RGB)
    np.testing.assert_array_equal(next(s for s in got if isinstance(s, Frame)).image, png)


@pytest.mark.data
def test_kitti_raw_spec_finds_calibration_beside_or_given(data_dir, tmp_path):
    from teleview.sensors.kitti import KittiRawSource

    real = data_dir / "kitti" / "raw_2011_09_26_drive_0001_timestamps"
    calib = data_dir / "kitti" / "raw_2011_09_26_calib"
    date_dir = tmp_path / "2011_09_26"
    drive = date_dir / "2011_09_26_drive_0001_sync"
    d = drive / "image_02"
    (d / "data").mkdir(parents=True)
    shutil.copy(real / "image_02" / "timestamps.txt", d / "timestamps.txt")
    for k in range(2):
        cv2.imwrite(str(d / "data" / f"{k:010d}.png"), np.full((375, 1242, 3), 40 * k, np.uint8))
    src = open_source(f"kitti:{drive},calib={calib}")
    assert isinstance(src, KittiRawSource)
    frames = list(src)
    assert len(frames) == 2 and frames[1].capture_ns > frames[0].capture_ns
    # the rig holds the sensors the drive has: camera 2, no velodyne_points/ folder, so no lidar
    assert list(src.rig.cameras) == ["cam2"] and src.rig.lidars == {}
    for name in ("calib_cam_to_cam.txt", "calib_velo_to_cam.txt"):
        shutil.copy(calib / name, date_dir / name)
    assert isinstance(open_source(f"kitti:{drive}"), KittiRawSource)  # the date folder above the drive


# -- record and info -------------------------------------------------------------------------------------------
def _stream_rows(text: str) -> dict[str, list[str]]:
    """The 'streams' table of `teleview info`: name -> [kind, nominal, measured, delivered, samples read]."""
    rows, on = {}, False
    for line in text.splitlines():
        if line.startswith("streams"):
            on = True
        elif on and line.startswith("│"):
            cells = [c.strip() for c in line.strip("│").split("│")]
            rows[cells[0]] = cells[1:]
    return rows


def test_record_sim_then_replay_equals_the_simulator(tmp_path):
    out = tmp_path / "sim.mcap"
    proc = _teleview("record", SIM, "--out", str(out), "--frames", "12", "--image-format", "png")
    assert proc.returncode == 0, proc.stderr
    assert "12 samples (cam_a 5, cam_b 5, lidar 2)" in proc.stdout
    direct = open_source(SIM)
    with McapSource(out) as replay:
        got = list(replay)
        assert replay.report.complete
        assert set(replay.rig.cameras) == {"cam_a", "cam_b"} and set(replay.rig.occluders) == {"boom"}
    assert len(got) == 12
    for b in got:
        assert_same(direct.read(), b)


def test_record_duration_counts_capture_time(tmp_path):
    out = tmp_path / "d.mcap"
    proc = _teleview("record", SIM, "--out", str(out), "--duration", "0.2", "--image-format", "png")
    assert proc.returncode == 0, proc.stderr
    with McapSource(out) as src:
        times = [s.capture_ns for s in src]
    # cameras at 25 Hz (0, 40, ..., 160 ms: 5 each) and the lidar at 10 Hz (0, 100 ms: 2): all before 200 ms
    assert len(times) == 12 and max(times) < 200_000_000


def test_record_gst_live_camera_and_info_of_the_file(tmp_path):
    out = tmp_path / "gst.mcap"
    proc = _teleview("record", BALL, "--out", str(out), "--frames", "8")
    assert proc.returncode == 0, proc.stderr
    with McapSource(out) as src:
        frames = list(src)
        assert list(src.rig.cameras) == ["camera"]
    assert len(frames) == 8 and {f.image.shape for f in frames} == {(120, 160, 3)}
    t = np.array([f.capture_ns for f in frames])
    seq = np.array([f.seq for f in frames])
    assert np.all(np.diff(t) > 0) and np.all(np.diff(seq) > 0)
    # 30 fps caps: capture times step by 1/30 s per buffer, so a gap in seq (a dropped frame) is a gap in time
    np.testing.assert_allclose(np.diff(t), np.diff(seq) * 1e9 / 30, atol=1e3)
    info = _teleview("info", str(out), "-n", "8")
    assert info.returncode == 0, info.stderr
    row = _stream_rows(info.stdout)["camera"]
    # nominal 30 Hz; measured = frames over their capture-time span, which a dropped frame (a seq gap, possible on
    # a loaded machine: the camera is live) lowers exactly as the seq numbers say
    measured_hz = 30.0 * (len(seq) - 1) / (seq[-1] - seq[0])
    assert row[:2] == ["camera", "30"] and row[2] == f"{measured_hz:.2f}" and row[4] == "8"
    assert "complete; 8 samples read" in info.stdout


def test_info_prints_rig_and_measured_rates_for_sim():
    from teleview.sim import SimConfig

    proc = _teleview("info", SIM, "-n", "6", "--seconds", "30")
    assert proc.returncode == 0, proc.stderr
    out = proc.stdout
    fx = SimConfig().cameras[0].fx_px * 160 / 1280  # 87.5 px
    assert f"{fx:.2f} {fx:.2f}" in out
    assert "160x90" in out and "16 x 128" in out and "boom" in out
    rows = _stream_rows(out)
    # SimConfig defaults: cameras 25 Hz, lidar 10 Hz; measured on the capture times of the samples read
    # reading stops when the slowest stream (the lidar) has 6 scans, at 500 ms: cam_a has frames 0..480 ms, 13
    assert rows["cam_a"][:3] == ["camera", "25", "25.00"] and rows["cam_a"][4] == str(500 // 40 + 1)
    assert rows["lidar"][:3] == ["lidar", "10", "10.00"] and rows["lidar"][4] == "6"


def test_record_bad_source_and_options_exit_2(tmp_path):
    # in-process through the real typer app (the same code path as the console script, without a new interpreter)
    from typer.testing import CliRunner

    from teleview.cli.main import app

    run = CliRunner().invoke
    res = run(app, ["record", "bogus", "--out", str(tmp_path / "x.mcap")])
    assert res.exit_code == 2 and "unknown source 'bogus'" in res.stderr and "accepted forms" in res.stderr
    res = run(app, ["record", SIM, "--out", str(tmp_path / "x.mcap"), "--frames", "2", "--duration", "1"])
    assert res.exit_code == 2 and "not both" in res.stderr
    res = run(app, ["record", SIM, "--out", str(tmp_path / "x.mcap"), "--image-format", "bmp"])
    assert res.exit_code == 2 and "--image-format must be jpeg, png or h264" in res.stderr
    res = run(app, ["record", SIM, "--out", str(tmp_path / "x.mcap"), "--video", "bmp"])
    assert res.exit_code == 2 and "--video must be jpeg, png or h264" in res.stderr
    res = run(app, ["info", "gst:nosuchsrc"])
    assert res.exit_code == 2 and "could not be built" in res.stderr
    res = run(app, ["info", "sim:sed=1"])
    assert res.exit_code == 2 and "did you mean 'seed'" in res.stderr
    assert not (tmp_path / "x.mcap").exists()


def test_record_ctrl_c_closes_the_file_properly(tmp_path):
    out = tmp_path / "endless.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleview.cli.main",
            "record",
            "sim:width=64,height=36,columns=64,beams=8",
            "--out",
            str(out),
        ],
        stdout=subprocess.PIPE,
        stderr=subprocess.PIPE,
        text=True,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 200_000):
            time.sleep(0.2)
        proc.send_signal(signal.SIGINT)
        stdout, stderr = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 0, stderr
    assert "wrote" in stdout
    with McapSource(out) as src:
        n = len(list(src))
        assert src.report.complete and not src.report.damaged
    assert n > 10


def test_mcap_spec_with_rig_override(tmp_path):
    from dataclasses import replace

    from test_mcap import TinySource

    from teleview.rig.toml_io import rig_to_toml, save_rig
    from teleview.sensors.mcap_io import record

    path = tmp_path / "tiny.mcap"
    record(TinySource(n_frames=2), path)
    other = replace(tiny_rig(), name="recalibrated")
    rig_file = save_rig(other, tmp_path / "recal.toml")
    for spec in (str(path), f"mcap:{path}"):
        with open_source(spec) as src:
            assert src.rig.name == "tiny"
        with open_source(spec, rig=rig_file) as src:
            assert rig_to_toml(src.rig) == rig_to_toml(other)
            assert len(list(src)) == 3


def test_info_reports_a_cut_off_recording(tmp_path):
    from test_mcap import TinySource
    from typer.testing import CliRunner

    from teleview.cli.main import app
    from teleview.sensors.mcap_io import record

    path = tmp_path / "full.mcap"
    record(TinySource(), path)
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(path.read_bytes()[: path.stat().st_size // 2])
    res = CliRunner().invoke(app, ["info", str(cut), "-n", "100"])
    assert res.exit_code == 0, res.stderr
    assert "incomplete (no footer), cut off at byte" in res.stdout


def test_record_cli_killed_with_sigkill_leaves_a_readable_file(tmp_path):
    out = tmp_path / "killed.mcap"
    proc = subprocess.Popen(
        [
            sys.executable,
            "-m",
            "teleview.cli.main",
            "record",
            "sim:width=64,height=36,columns=64,beams=8",
            "--out",
            str(out),
        ],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    try:
        deadline = time.monotonic() + 120
        while time.monotonic() < deadline and (not out.exists() or out.stat().st_size < 150_000):
            time.sleep(0.1)
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    size = out.stat().st_size
    with McapSource(out) as src:
        got = list(src)
        rep = src.report
    assert not rep.complete and not rep.damaged
    assert len(got) > 10
    # what was recovered is what the simulator produced, in order
    direct = open_source("sim:width=64,height=36,columns=64,beams=8")
    for s in got[:5]:
        d = direct.read()
        assert (d.sensor, d.capture_ns, d.seq) == (s.sensor, s.capture_ns, s.seq)
    assert rep.truncated_at is None or rep.truncated_at < size
