"""Hostile numbers, run as a user runs the commands: every number a user gives (rig.toml, sim spec strings,
topology pattern cameras, study files, command options) is checked before any work, and a bad one is a one-line
error (exit code 2, no traceback, no MemoryError, no hour of computing "0.0000 [-inf, inf]") naming the file
and the field or the option.
"""

from __future__ import annotations

import re
from pathlib import Path

import pytest
from test_hostile_inputs_files import EXAMPLES, SIM, assert_user_error, teleview

RIG = EXAMPLES / "stereo_lidar.rig.toml"
STUDY = EXAMPLES / "qoe" / "study.toml"


def _edit(text: str, pattern: str, replacement: str) -> str:
    out, n = re.subn(pattern, replacement, text, count=1, flags=re.M)
    assert n == 1, pattern
    return out


def _design(rig: Path) -> list[str]:
    return [
        "sync",
        "design",
        "--rig",
        str(rig),
        "--speed",
        "1",
        "--max-uncertainty",
        "0.1",
        "--samples",
        "200",
    ]


# -- rig.toml ----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("pattern", "replacement", "field"),
    [
        (r"^width = 1280", "width = 1000000000", "cameras.left.width"),
        (r"^height = 720", "height = 0", "cameras.left.height"),
        (r"^cx = 639.5", "cx = 1e6", "cameras.left.cx"),
        (r"^cy = 359.5", "cy = -400.0", "cameras.left.cy"),
        (r"^fx = 1000.0", "fx = -1.0", "cameras.left.fx"),
        (r"^fy = 1000.0", "fy = nan", "cameras.left.fy"),
        (r"translation_m = \[0.0, 0.06, 1.5\]", "translation_m = [1e300, 0.06, 1.5]", "translation_m"),
        (r"translation_m = \[0.0, 0.06, 1.5\]", "translation_m = [0.0, inf, 1.5]", "translation_m"),
        (
            r"rotation_rpy_deg = \[-90.0, 0.0, -90.0\]",
            "rotation_matrix = [[1, 0, 0], [0, 2, 0], [0, 0, 1]]",
            "rotation_matrix",
        ),
        (r"^rate_hz = 25.0", "rate_hz = 1e12", "rate_hz"),
    ],  # fmt: skip
)
def test_rig_number_out_of_range_is_one_line_naming_file_and_field(tmp_path, pattern, replacement, field):
    rig = tmp_path / "rig.toml"
    rig.write_text(_edit(RIG.read_text(), pattern, replacement))
    proc = teleview(*_design(rig), timeout=120)
    assert_user_error(proc, str(rig), field)


def test_lidar_with_a_hundred_thousand_beams_is_refused(tmp_path):
    text = RIG.read_text()
    assert "beams = 64" in text
    rig = tmp_path / "rig.toml"
    rig.write_text(text.replace("beams = 64", "beams = 100000"))
    proc = teleview("record", "sim", "--rig", rig, "--out", tmp_path / "x.mcap", "-n", "1")
    assert_user_error(proc, str(rig), "lidars.", "beams")
    assert not (tmp_path / "x.mcap").exists()


# -- sim spec strings -------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("spec", "fragment"),
    [
        ("sim:width=200000,height=100000", "width"),
        ("sim:width=-5,height=10", "width"),
        ("sim:fps=inf", "fps"),
        ("sim:fps=0", "rate_hz"),
        ("sim:beams=100000", "beams"),
        ("sim:columns=0", "columns"),
        ("sim:duration=-1", "duration"),
        ("sim:duration=nan", "duration"),
        ("sim:seed=-3", "seed"),
    ],
)
def test_sim_spec_number_out_of_range_is_one_line(tmp_path, spec, fragment):
    proc = teleview("record", spec, "--out", tmp_path / "x.mcap", "-n", "1", timeout=120)
    assert_user_error(proc, fragment)
    assert not (tmp_path / "x.mcap").exists()


def test_huge_pattern_camera_in_a_topology_is_one_line(tmp_path):
    text = (EXAMPLES / "topology_one_machine.toml").read_text()
    topo = tmp_path / "topology.toml"
    topo.write_text(text.replace('source = "pattern:640x480@25"', 'source = "pattern:100000x100000@25"', 1))
    proc = teleview("node", "cam_a", "--topology", topo, "--duration", "1", timeout=120)
    assert_user_error(proc, f"{topo}:", "16384 pixels")  # the file, its line, and the limit
    up = teleview("stream", "up", topo, "--duration", "1", timeout=120)  # refused before any node starts
    assert_user_error(up, f"{topo}:", "16384 pixels")


# -- study files --------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("pattern", "replacement", "field"),
    [
        (r"^repetitions = 1", "repetitions = 1000000000", "study.repetitions"),
        (r"^training_trials = 2", "training_trials = -1", "study.training_trials"),
        (r"^seed = 2021", "seed = -7", "study.seed"),
        (
            r'^levels = \["overhead", "ground"\]',
            "levels = [" + ", ".join(f'"v{i}"' for i in range(1000)) + "]",
            "factors[0].levels",
        ),
        (r"^low = 1", "low = 1.5", "scales.helpfulness5.low"),
        (r"^high = 5", "high = 100000", "scales.helpfulness5"),
    ],  # fmt: skip
)
def test_study_number_out_of_range_is_one_line_naming_file_and_field(tmp_path, pattern, replacement, field):
    study = tmp_path / "study.toml"
    study.write_text(_edit(STUDY.read_text(), pattern, replacement))
    proc = teleview("qoe", "plan", study, "-n", "3", "--out", tmp_path / "plan.csv")
    assert_user_error(proc, str(study), field)
    assert not (tmp_path / "plan.csv").exists()


def test_study_measure_range_that_is_not_a_number_is_one_line(tmp_path):
    study = tmp_path / "study.toml"
    study.write_text(STUDY.read_text() + '\n[[measures]]\nname = "time"\nkind = "task"\nmin = "abc"\n')
    proc = teleview("qoe", "plan", study, "-n", "3", "--out", tmp_path / "plan.csv")
    assert_user_error(proc, str(study), ".min", "finite number")


# -- command options -------------------------------------------------------------------------------------------------
@pytest.mark.parametrize(
    ("args", "fragment"),
    [
        (["qoe", "power", "--rho", "1.5"], "--rho"),
        (["qoe", "power", "--rho", "-1"], "--rho"),
        (["qoe", "power", "--power", "1.0"], "--power"),
        (["qoe", "power", "--alpha", "0"], "--alpha"),
        (["qoe", "power", "--sd", "nan"], "--sd"),
        (["qoe", "power", "--delta", "0"], "--delta"),
        (["qoe", "power", "--levels", "3", "--epsilon", "0.1"], "--epsilon"),
        (["qoe", "power", "--rho", "abc"], "--rho"),
        (["qoe", "plan", str(STUDY), "-n", "100000000"], "--participants"),
        (["sync", "design", "--rig", str(RIG), "--speed", "nan", "--max-uncertainty", "0.1"], "--speed"),
        (
            [
                "sync",
                "design",
                "--rig",
                str(RIG),
                "--speed",
                "1",
                "--max-uncertainty",
                "0.1",
                "--percentile",
                "150",
            ],
            "--percentile",
        ),
        (["sync", "figure", "--out", "figs", "--width", "100000"], "--width"),
        (["sync", "optimise", "--baselines", "0,-1"], "--baselines"),
        (["sync", "optimise", "--min-overlap", "inf"], "--min-overlap"),
        (["sync", "from-timestamps", ".", "--resolution-scale", "1e9"], "--resolution-scale"),
        (["record", SIM, "--out", "x.mcap", "--jpeg-quality", "1000"], "--jpeg-quality"),
    ],  # fmt: skip
)
def test_option_out_of_range_is_one_line_naming_the_option(tmp_path, args, fragment):
    proc = teleview(*args, cwd=tmp_path, timeout=120)
    assert_user_error(proc, fragment)
    assert list(tmp_path.iterdir()) == []  # refused before anything was written


def test_calib_lidar_edge_offset_nan_is_one_line(data_dir, tmp_path):
    obj = data_dir / "kitti" / "object"
    proc = teleview(
        "calib", "lidar", obj / "calib" / "000000.txt", "--image", obj / "image_2" / "000000.png",
        "--scan", obj / "velodyne" / "000000.bin", "--camera", "cam2", "--lidar", "velodyne",
        "--edge-offset", "nan",
    )  # fmt: skip
    assert_user_error(proc, "--edge-offset")


def test_a_bug_still_prints_its_traceback_and_exits_1(monkeypatch):
    """The policy's other half: an error that is not the user's is not hidden behind one line."""
    from typer.testing import CliRunner

    import teleview.qoe.power as power
    from teleview.cli.main import app

    def broken(*_args, **_kwargs):
        raise ZeroDivisionError("a bug")

    monkeypatch.setattr(power, "sd_of_difference", broken)
    res = CliRunner().invoke(app, ["qoe", "power"])
    assert res.exit_code == 1
    assert isinstance(res.exception, ZeroDivisionError)
