"""`teleview calib` with a chosen lens model, the image checks of `calib lidar`, the help that agrees with the
parser, and the default assessment (target-based against targetless)."""

from __future__ import annotations

import json
import re
import shutil

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from teleview.cli.main import app

runner = CliRunner()


def _board_toml(tmp_path):
    path = tmp_path / "board.toml"
    path.write_text('[board]\ntype = "chessboard"\ncolumns = 9\nrows = 6\nsquare_m = 0.030\n')
    return path


@pytest.mark.data
def test_calib_target_with_zhangs_model_writes_opencvs_camera(data_dir, tmp_path):
    """`--model k1k2` on the left images: the rig it writes holds the camera cv2.calibrateCamera gives with
    CALIB_ZERO_TANGENT_DIST | CALIB_FIX_K3 on the same corners (the oracle; the corners are detected here with
    OpenCV's sector-based detector, which the command uses, so both see the same points). `--fix k3=0.01` holds k3
    at 0.01 as OpenCV's CALIB_USE_INTRINSIC_GUESS | CALIB_FIX_K3 does."""
    from teleview.calibration.detect import detect_images
    from teleview.calibration.targets import Board
    from teleview.rig.toml_io import read_rig_toml

    images = sorted((data_dir / "calib" / "opencv_stereo").glob("left*.jpg"))
    board = _board_toml(tmp_path)
    det = detect_images(images, Board("chessboard", 9, 6, 0.030))
    obj = [d.object_points.astype(np.float32) for d in det.detections]
    img = [d.image_points.astype(np.float32) for d in det.detections]
    crit = (cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 1000, 1e-16)
    k0 = np.array([[530.0, 0, 320], [0, 530.0, 240], [0, 0, 1]])
    for fix, flags, guess in (
        ([], cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3, None),
        (
            ["--fix", "k3=0.01"],
            cv2.CALIB_ZERO_TANGENT_DIST | cv2.CALIB_FIX_K3 | cv2.CALIB_USE_INTRINSIC_GUESS,
            0.01,
        ),
    ):
        out = tmp_path / f"rig{len(fix)}.toml"
        args = ["calib", "target", *map(str, images), "--board", str(board), "--model", "k1k2", *fix]
        res = runner.invoke(app, [*args, "--keep-outliers", "--out", str(out)])
        assert res.exit_code == 0, res.output
        assert "lens model k1k2 (free k1 k2; held p1 = 0, p2 = 0, k3 = " in res.output
        d0 = None if guess is None else np.array([0, 0, 0, 0, guess], dtype=np.float64)
        _, k, d, _, _ = cv2.calibrateCamera(
            obj, img, (640, 480), None if guess is None else k0.copy(), d0, flags=flags, criteria=crit
        )
        cam = read_rig_toml(out).camera("left")
        # the command solves on the detector's float64 corners, OpenCV on float32 ones: 1e-6 relative
        np.testing.assert_allclose(cam.K, k, rtol=1e-6)
        np.testing.assert_allclose(cam.dist[:2], d.ravel()[:2], rtol=1e-5)
        assert cam.dist[2] == cam.dist[3] == 0 and cam.dist[4] == (guess or 0.0)


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--model", "k1k2p2"], "lens model must be one of"),
        (["--fix", "k3=abc"], "--fix 'k3=abc': expected NAME=VALUE"),
        (["--fix", "k3=inf"], "finite"),
        (["--model", "fisheye", "--fix", "p1=0"], "not a parameter of the fisheye lens model"),
    ],
)
def test_calib_target_bad_lens_model_is_one_line(tmp_path, args, message):
    img = tmp_path / "cam01.png"
    cv2.imwrite(str(img), np.zeros((8, 8), np.uint8))
    res = runner.invoke(
        app, ["calib", "target", str(img), "--board", str(_board_toml(tmp_path)), *args, "--out", "r.toml"]
    )
    assert res.exit_code == 2, res.output
    assert message in res.output and len(res.output.strip().splitlines()) == 1


def test_help_shows_the_forms_the_parser_takes(tmp_path):
    """--known-distance's help example runs as written (here it reaches the image check, past the parser);
    --grid's help keeps its "[row, column]" and "[camera, position]" through rich markup."""
    res = runner.invoke(app, ["calib", "targetless", "--help"], env={"COLUMNS": "300"})
    assert res.exit_code == 0
    text = " ".join(res.output.split())
    assert "IMAGE_A IMAGE_B METRES" in text and "<str,str,float>" not in text
    assert "each image's [camera, position]" in text
    example = re.search(r"as three values: (--known-distance \S+ \S+ \S+)", text).group(1).split()
    img = tmp_path / "x.png"
    cv2.imwrite(str(img), np.zeros((8, 8), np.uint8))
    res = runner.invoke(app, ["calib", "targetless", str(img), *example, "--work", str(tmp_path / "w")])
    assert res.exit_code == 2 and f"{example[1]!r} is not one of the images" in res.output, res.output
    res = runner.invoke(app, ["calib", "assess", "--help"], env={"COLUMNS": "300"})
    assert "each view's [row, column]" in " ".join(res.output.split())


def _kitti(data_dir):
    root = data_dir / "kitti" / "object"
    return root


@pytest.mark.data
def test_calib_lidar_refuses_an_image_of_another_size(data_dir):
    """KITTI frame 000001 (1242x375, another drive) against frame 000000's calibration (1224x370)."""
    root = _kitti(data_dir)
    res = runner.invoke(
        app,
        [
            "calib",
            "lidar",
            str(root / "calib" / "000000.txt"),
            "--image",
            str(root / "image_2" / "000001.png"),
            "--scan",
            str(root / "velodyne" / "000000.bin"),
            "--camera",
            "cam2",
            "--lidar",
            "velodyne",
        ],
    )
    assert res.exit_code == 2
    line = res.output.strip()
    assert len(line.splitlines()) == 1 and "correction" not in line
    assert "000001.png: the image is 1242x375 but camera 'cam2'" in line and "is 1224x370" in line


@pytest.mark.data
def test_calib_lidar_refuses_an_image_whose_own_calibration_differs(data_dir, tmp_path):
    """Same size, other calibration: frame 000001's image made 1224x370, in a KITTI folder whose calib file is
    frame 000001's, against frame 000000's calibration (fx 721.54 against 707.05)."""
    root = _kitti(data_dir)
    (tmp_path / "image_2").mkdir()
    (tmp_path / "calib").mkdir()
    image = cv2.resize(cv2.imread(str(root / "image_2" / "000001.png")), (1224, 370))
    cv2.imwrite(str(tmp_path / "image_2" / "000001.png"), image)
    shutil.copy(root / "calib" / "000001.txt", tmp_path / "calib" / "000001.txt")
    args = [
        "calib",
        "lidar",
        str(root / "calib" / "000000.txt"),
        "--image",
        str(tmp_path / "image_2" / "000001.png"),
        "--scan",
        str(root / "velodyne" / "000000.bin"),
        "--camera",
        "cam2",
        "--lidar",
        "velodyne",
    ]
    res = runner.invoke(app, args)
    assert res.exit_code == 2
    line = res.output.strip()
    assert (
        len(line.splitlines()) == 1
        and "its own calibration" in line
        and "fx 721.54" in line
        and "fx 707.05" in line
    ), line
    # the library refuses a mismatched size too
    from teleview.calibration.lidar_camera import EdgeFrame
    from teleview.rig.load import load_rig

    cam = load_rig(root / "calib" / "000000.txt").camera("cam2")
    with pytest.raises(ValueError, match="image is 1242x375 but camera 'cam2' is 1224x370"):
        EdgeFrame(cam, np.zeros((375, 1242, 3), np.uint8), np.zeros((1, 3)))


def test_calib_assess_target_only_shows_each_step(tmp_path):
    js = tmp_path / "a.json"
    res = runner.invoke(app, ["calib", "assess", "--target-only", "--placements", "4", "--json", str(js)])
    assert res.exit_code == 0, res.output
    assert (
        "[1/3] simulating the dolly" in res.output
        and "[3/3] target-based calibration, rig-constrained" in res.output
    )
    data = json.loads(js.read_text())
    assert [m["method"] for m in data["methods"]] == ["every view alone", "rig-constrained"]
    assert data["config"]["targetless"] is False
    res = runner.invoke(app, ["calib", "assess", "--target-only", "--targetless", str(tmp_path / "t")])
    assert res.exit_code == 2 and "cannot go with --target-only" in res.output


@pytest.mark.slow
def test_calib_assess_by_default_compares_target_based_and_targetless(tmp_path):
    """The default assessment is the thesis's comparison: the target-based calibrations and the targetless one
    (structure from motion on rendered views), scored against the simulator's exact cameras (the oracle). On the
    thesis's dolly (Paper I, Fig. 5.4) the target-based rig-constrained estimate of the camera spacing is the
    tighter one; here the rig-constrained board calibration's column-distance MSE is below SfM's, as measured in
    benchmarks/results/calib_targetless.json (0.26 mm^2 for SfM)."""
    js = tmp_path / "a.json"
    res = runner.invoke(app, ["calib", "assess", "--json", str(js)])
    assert res.exit_code == 0, res.output
    for k in range(1, 6):
        assert f"[{k}/5] " in res.output
    data = json.loads(js.read_text())
    methods = {m["method"]: m for m in data["methods"]}
    assert list(methods) == ["every view alone", "rig-constrained", "targetless (SfM)"]
    sfm = methods["targetless (SfM)"]
    assert sfm["truth"]["focal_rel_error"] < 0.01 and sfm["column_distance_mse_mm2"] < 2.0
    assert methods["rig-constrained"]["column_distance_mse_mm2"] < sfm["column_distance_mse_mm2"]
