"""Hostile inputs against files, run as a user runs the commands: never write over an input, never replace an
output without --force, outputs written whole, output folders made before the work, and damaged or binary input
files a one-line error (exit code 2, no traceback) naming the file.

Each test sends one attack through the real command line (a subprocess) and checks the exit code, that stderr is
one line naming the file or field, and that inputs and existing outputs are byte for byte unchanged.
"""

from __future__ import annotations

import hashlib
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parent.parent
EXAMPLES = REPO / "examples"
SIM = "sim:width=64,height=36,columns=64,beams=8,seed=1"


def teleview(*args: str, cwd: Path | None = None, timeout: float = 300) -> subprocess.CompletedProcess:
    env = {**os.environ, "COLUMNS": "200", "MPLBACKEND": "Agg"}
    return subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", *map(str, args)],
        capture_output=True,
        text=True,
        timeout=timeout,
        cwd=cwd,
        env=env,
    )


def digest(path: Path) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def assert_user_error(proc: subprocess.CompletedProcess, *fragments: str) -> str:
    """Exit code 2, no traceback, and exactly one line on stderr, ``error: ...`` holding every fragment."""
    everything = proc.stdout + proc.stderr
    assert "Traceback" not in everything, everything
    assert proc.returncode == 2, everything
    lines = [line for line in proc.stderr.splitlines() if line.strip()]
    assert len(lines) == 1, proc.stderr
    assert lines[0].startswith("error: "), lines[0]
    for fragment in fragments:
        assert fragment in lines[0], lines[0]
    return lines[0]


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> Path:
    """A small teleview recording of the simulator (two cameras, a lidar)."""
    path = tmp_path_factory.mktemp("rec") / "b.mcap"
    proc = teleview("record", SIM, "--out", path, "-n", "20")
    assert proc.returncode == 0, proc.stderr
    return path


# -- record: the input and existing outputs ------------------------------------------------------------------
def test_record_refuses_to_write_over_its_own_input(recording, tmp_path):
    rec = shutil.copy(recording, tmp_path / "b.mcap")
    before = digest(rec)
    proc = teleview("record", "b.mcap", "--out", "b.mcap", cwd=tmp_path)
    assert_user_error(proc, "--out b.mcap", "is the input")
    assert digest(rec) == before


def test_record_refuses_its_input_under_another_name_even_with_force(recording, tmp_path):
    rec = shutil.copy(recording, tmp_path / "b.mcap")
    (tmp_path / "link.mcap").symlink_to("b.mcap")
    (tmp_path / "sub").mkdir()
    before = digest(rec)
    proc = teleview("record", "link.mcap", "--out", "sub/../b.mcap", "--force", cwd=tmp_path)
    assert_user_error(proc, "is the input")
    assert digest(rec) == before


def test_record_refuses_the_rig_file_as_output(recording, tmp_path):
    rig = shutil.copy(EXAMPLES / "stereo_lidar.rig.toml", tmp_path / "rig.toml")
    before = digest(rig)
    proc = teleview("record", recording, "--rig", rig, "--out", rig, "--force")
    assert_user_error(proc, "is the input")
    assert digest(rig) == before


def test_record_does_not_replace_an_existing_file_without_force(recording, tmp_path):
    out = shutil.copy(recording, tmp_path / "old.mcap")
    before = digest(out)
    proc = teleview("record", SIM, "--out", out, "-n", "3")
    assert_user_error(proc, str(out), "exists", "--force")
    assert digest(out) == before


def test_record_with_force_replaces_the_file_by_a_whole_recording(recording, tmp_path):
    from teleview.sensors.mcap_io import McapSource

    out = tmp_path / "old.mcap"
    out.write_bytes(b"an older file")
    proc = teleview("record", SIM, "--out", out, "-n", "4", "--force")
    assert proc.returncode == 0, proc.stderr
    with McapSource(out) as src:
        assert len(list(src)) == 4 and src.report.complete
    assert [p.name for p in tmp_path.iterdir()] == ["old.mcap"]  # no temporary file left behind


def test_record_into_a_folder_that_is_a_file_fails_before_recording(tmp_path):
    (tmp_path / "afile").write_text("x")
    proc = teleview("record", SIM, "--out", tmp_path / "afile" / "r.mcap", "-n", "2")
    assert_user_error(proc, "afile", "cannot create the folder")


def test_view_does_not_replace_an_existing_rrd_without_force(recording, tmp_path):
    out = tmp_path / "old.rrd"
    out.write_bytes(b"older viewer log")
    proc = teleview("view", recording, "--rerun", out, "-n", "2")
    assert_user_error(proc, "--rerun", "exists", "--force")
    assert out.read_bytes() == b"older viewer log"


# -- other commands' outputs -----------------------------------------------------------------------------------
def test_render_refuses_a_folder_that_is_not_empty(recording, tmp_path):
    out = tmp_path / "render"
    out.mkdir()
    (out / "keep.png").write_bytes(b"precious")
    proc = teleview("render", recording, "--out", out, "-n", "1")
    assert_user_error(proc, str(out), "not empty", "--force")
    assert [p.name for p in out.iterdir()] == ["keep.png"]


def test_qoe_plan_refuses_to_replace_without_force(tmp_path):
    out = tmp_path / "plan.csv"
    out.write_text("participant\nP99\n")
    proc = teleview("qoe", "plan", EXAMPLES / "qoe" / "study.toml", "-n", "3", "--out", out)
    assert_user_error(proc, str(out), "--force")
    assert out.read_text() == "participant\nP99\n"


def test_qoe_plan_refuses_to_write_over_the_study_even_with_force(tmp_path):
    study = shutil.copy(EXAMPLES / "qoe" / "study.toml", tmp_path / "study.toml")
    before = digest(study)
    proc = teleview("qoe", "plan", study, "-n", "3", "--out", study, "--force")
    assert_user_error(proc, "is the input")
    assert digest(study) == before


def test_qoe_report_refuses_a_folder_that_is_not_empty(tmp_path):
    out = tmp_path / "report"
    out.mkdir()
    (out / "index.html").write_text("last week's report")
    data = tmp_path / "data.csv"
    assert (
        teleview("qoe", "simulate", EXAMPLES / "qoe" / "study.toml", "-n", "4", "--out", data).returncode == 0
    )
    proc = teleview("qoe", "report", data, "--out", out)
    assert_user_error(proc, "not empty", "--force")
    assert (out / "index.html").read_text() == "last week's report"


def test_sync_design_json_refuses_to_replace_without_force(tmp_path):
    out = tmp_path / "design.json"
    out.write_text("{}")
    rig = EXAMPLES / "stereo_lidar.rig.toml"
    proc = teleview("sync", "design", "--rig", rig, "--speed", "1", "--max-uncertainty", "0.1", "--json", out)
    assert_user_error(proc, "--json", "exists")
    assert out.read_text() == "{}"


def test_calib_target_refuses_an_existing_rig_before_detecting(tmp_path, data_dir):
    out = tmp_path / "rig.toml"
    out.write_text("# my calibration\n")
    images = sorted((data_dir / "calib" / "opencv_stereo").glob("left0[1-3].jpg"))
    board = EXAMPLES / "calib" / "opencv_stereo_chessboard.toml"
    proc = teleview("calib", "target", *images, "--board", board, "--out", out)
    assert_user_error(proc, str(out), "--force")
    assert out.read_text() == "# my calibration\n"


def test_calib_target_makes_the_out_folder_before_the_work(tmp_path, data_dir):
    out = tmp_path / "new" / "folder" / "rig.toml"
    images = sorted((data_dir / "calib" / "opencv_stereo").glob("left0[1-4].jpg"))
    board = EXAMPLES / "calib" / "opencv_stereo_chessboard.toml"
    proc = teleview("calib", "target", *images, "--board", board, "--out", out)
    assert proc.returncode == 0, proc.stderr
    assert "[cameras.left]" in out.read_text()


def test_calib_lidar_refuses_to_write_over_the_rig_it_reads(tmp_path, data_dir):
    obj = data_dir / "kitti" / "object"
    rig = shutil.copy(obj / "calib" / "000000.txt", tmp_path / "000000.txt")
    before = digest(rig)
    proc = teleview(
        "calib", "lidar", rig, "--image", obj / "image_2" / "000000.png", "--scan", obj / "velodyne" / "000000.bin",
        "--camera", "cam2", "--lidar", "velodyne", "--out", rig, "--force",
    )  # fmt: skip
    assert_user_error(proc, "is the input")
    assert digest(rig) == before


def test_replacing_leaves_the_old_file_when_the_writer_fails(tmp_path):
    from teleview.files import replacing

    out = tmp_path / "result.json"
    out.write_text("old")
    with pytest.raises(RuntimeError), replacing(out) as tmp:
        tmp.write_text("half a new fi")
        raise RuntimeError("the writer died")
    assert out.read_text() == "old"
    assert [p.name for p in tmp_path.iterdir()] == ["result.json"]


# -- damaged and binary input files ------------------------------------------------------------------------------
@pytest.fixture
def kitti_copy(tmp_path, data_dir) -> Path:
    root = tmp_path / "kitti"
    for sub in ("calib", "image_2", "velodyne"):
        shutil.copytree(data_dir / "kitti" / "object" / sub, root / sub)
    return root


def test_truncated_kitti_scan_is_one_line_naming_the_file(kitti_copy):
    scan = kitti_copy / "velodyne" / "000000.bin"
    scan.write_bytes(scan.read_bytes()[:100_003])
    proc = teleview("info", f"kitti:{kitti_copy}", "-n", "5")
    assert_user_error(proc, "000000.bin", "16 bytes per point")


def test_kitti_scan_of_a_multiple_of_4_bytes_but_not_16_is_refused_by_calib_lidar(kitti_copy):
    scan = kitti_copy / "velodyne" / "000000.bin"
    scan.write_bytes(scan.read_bytes()[:100_004])
    proc = teleview(
        "calib", "lidar", kitti_copy / "calib" / "000000.txt", "--image", kitti_copy / "image_2" / "000000.png",
        "--scan", scan, "--camera", "cam2", "--lidar", "velodyne",
    )  # fmt: skip
    assert_user_error(proc, "000000.bin", "16 bytes per point")


def test_garbled_png_is_one_line_naming_the_file(kitti_copy):
    png = kitti_copy / "image_2" / "000000.png"
    data = bytearray(png.read_bytes())
    data[300:6000] = bytes(5700)
    png.write_bytes(bytes(data))
    proc = teleview("info", f"kitti:{kitti_copy}", "-n", "5")
    assert_user_error(proc, "000000.png", "cannot read image")


def test_binary_study_file_is_one_line_naming_the_file(tmp_path):
    study = tmp_path / "study.toml"
    study.write_bytes(b"\x89\xfe\x00binary" * 20)
    proc = teleview("qoe", "plan", study, "-n", "3", "--out", tmp_path / "plan.csv")
    assert_user_error(proc, str(study), "not UTF-8")
    assert not (tmp_path / "plan.csv").exists()


def test_binary_rig_file_is_one_line_naming_the_file(tmp_path):
    rig = tmp_path / "rig.toml"
    rig.write_bytes(b"\xff\xfe\x00\x01" * 50)
    proc = teleview("sync", "design", "--rig", rig, "--speed", "1", "--max-uncertainty", "0.1")
    assert_user_error(proc, str(rig), "UTF-8")


def test_binary_topology_file_is_one_line_naming_the_file(tmp_path):
    topo = tmp_path / "topology.toml"
    topo.write_bytes(b"\x89PNG\r\n\x1a\n\x00\xff" * 30)
    proc = teleview("stream", "up", topo, "--duration", "1")
    assert_user_error(proc, str(topo))


def test_binary_qoe_table_is_one_line_naming_the_file(tmp_path):
    table = tmp_path / "data.csv"
    table.write_bytes(b"\xff\xd8\xff\xe0" + bytes(range(256)) * 4)
    proc = teleview("qoe", "validate", table)
    assert_user_error(proc, str(table), "not UTF-8")


def test_empty_qoe_table_does_not_validate(tmp_path):
    table = tmp_path / "data.csv"
    table.write_text("participant,trial,phase,measure,value\n")
    proc = teleview("qoe", "validate", table)
    assert_user_error(proc, str(table), "no observations")


def test_zero_byte_qoe_table_does_not_validate(tmp_path):
    table = tmp_path / "data.csv"
    table.write_bytes(b"")
    proc = teleview("qoe", "validate", table)
    assert_user_error(proc, str(table), "empty file")


def test_rig_that_does_not_match_the_recording_is_warned_about(recording, tmp_path):
    proc = teleview("info", recording, "--rig", EXAMPLES / "stereo_lidar.rig.toml", "-n", "1")
    assert proc.returncode == 0, proc.stderr
    warnings = [line for line in proc.stderr.splitlines() if line.startswith("warning: ")]
    assert len(warnings) == 1, proc.stderr
    assert "does not match the recording" in warnings[0]
    assert "cam_a" in warnings[0] and "left" in warnings[0]


def test_matching_rig_is_not_warned_about(recording, tmp_path):
    from teleview.rig.toml_io import save_rig
    from teleview.sensors.mcap_io import McapSource

    with McapSource(recording) as src:
        save_rig(src.rig, tmp_path / "same.toml")
    proc = teleview("info", recording, "--rig", tmp_path / "same.toml", "-n", "1")
    assert proc.returncode == 0, proc.stderr
    assert "warning" not in proc.stderr
