"""`teleview calib` end to end: the real stereo set to rig.toml (read back by teleview.rig), the simulated dolly
assessment, and the errors a user sees."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
from typer.testing import CliRunner

from teleview.cli.main import app

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "calib"
runner = CliRunner()


@pytest.mark.data
def test_calib_target_writes_a_rig_toml_and_a_report(data_dir, tmp_path):
    from teleview.rig.toml_io import read_rig_toml

    images = sorted(str(p) for p in (data_dir / "calib" / "opencv_stereo").glob("*.jpg"))
    out = tmp_path / "rig.toml"
    res = runner.invoke(
        app,
        [
            "calib",
            "target",
            *images,
            "--board",
            str(EXAMPLES / "opencv_stereo_chessboard.toml"),
            "--model",
            "pinhole4",
            "--out",
            str(out),
            "--report",
            str(tmp_path / "report"),
        ],
    )
    assert res.exit_code == 0, res.output
    assert "right_from_left" in res.output and "|T| = 99.4" in res.output
    rig = read_rig_toml(out)
    assert sorted(rig.cameras) == ["left", "right"]
    # rig frame = left camera; the right camera sits about 99.5 mm to its right (x of rig_from_right > 0)
    np.testing.assert_allclose(rig.camera("left").world_from_camera, np.eye(4), atol=1e-12)
    assert 0.0985 < rig.camera("right").world_from_camera[0, 3] < 0.1005
    assert (tmp_path / "report" / "report.md").exists() and (
        tmp_path / "report" / "left.png"
    ).stat().st_size > 10_000


def test_calib_target_bad_board_file(tmp_path):
    bad = tmp_path / "board.toml"
    bad.write_text("[board]\ntype = 'hexagons'\n")
    img = tmp_path / "cam01.png"
    img.write_bytes(b"")
    res = runner.invoke(
        app, ["calib", "target", str(img), "--board", str(bad), "--out", str(tmp_path / "r.toml")]
    )
    assert res.exit_code == 2
    assert "board.type must be 'chessboard' or 'charuco'" in res.output


def test_calib_target_too_few_views(tmp_path):
    import cv2
    from test_calib_helpers import render, tilted_homography

    from teleview.calibration.targets import load_board

    board = load_board(EXAMPLES / "opencv_stereo_chessboard.toml")
    paths = []
    for i, roll in enumerate((5, 10)):
        img, _ = render(board, tilted_homography(15 * (i + 1), roll_deg=roll))
        p = tmp_path / f"cam{i:02d}.png"
        cv2.imwrite(str(p), img)
        paths.append(str(p))
    res = runner.invoke(
        app, ["calib", "target", *paths, "--board", str(EXAMPLES / "opencv_stereo_chessboard.toml")]
    )
    assert res.exit_code == 2
    assert "camera 'cam': 2 views of the board, need at least 4" in res.output


def test_calib_assess_writes_figure_and_json(tmp_path):
    import json

    fig = tmp_path / "fig.png"
    js = tmp_path / "a.json"
    res = runner.invoke(
        app,
        ["calib", "assess", "--target-only", "--placements", "4", "--figure", str(fig), "--json", str(js)],
    )
    assert res.exit_code == 0, res.output
    data = json.loads(js.read_text())
    methods = {m["method"]: m for m in data["methods"]}
    assert set(methods) == {"every view alone", "rig-constrained"}
    assert (
        methods["rig-constrained"]["column_distance_mse_mm2"]
        < methods["every view alone"]["column_distance_mse_mm2"]
    )
    assert fig.stat().st_size > 10_000


def test_calib_lidar_mismatched_inputs(tmp_path):
    res = runner.invoke(
        app,
        [
            "calib",
            "lidar",
            str(tmp_path / "rig.toml"),
            "--image",
            "a.png",
            "--scan",
            "a.bin",
            "--scan",
            "b.bin",
            "--camera",
            "cam2",
            "--lidar",
            "velodyne",
        ],
    )
    assert res.exit_code == 2
    assert "1 --image but 2 --scan" in res.output


def _kitti_lidar_args(data_dir, *extra):
    root = data_dir / "kitti" / "object"
    return [
        "calib",
        "lidar",
        str(root / "calib" / "000000.txt"),
        "--image",
        str(root / "image_2" / "000000.png"),
        "--scan",
        str(root / "velodyne" / "000000.bin"),
        "--camera",
        "cam2",
        "--lidar",
        "velodyne",
        *extra,
    ]


@pytest.mark.data
def test_calib_lidar_on_a_kitti_frame_writes_what_the_library_refines(data_dir, tmp_path):
    """`teleview calib lidar` on KITTI frame 000000 (its own calib file as the rig) with the edge-offset profile:
    it prints the profile, and the rig it writes holds the pose that profile_edge_offset gives on the same frame
    (the oracle: the library called directly, on the image and scan read independently here)."""
    import cv2

    from teleview.calibration.lidar_camera import EdgeFrame, profile_edge_offset
    from teleview.rig.load import load_rig

    out = tmp_path / "rig.toml"
    res = runner.invoke(app, _kitti_lidar_args(data_dir, "--edge-offset", "profile", "--out", str(out)))
    assert res.exit_code == 0, res.output
    assert "edge-offset profile" in res.output and "edge offset" in res.output.splitlines()[-2]
    root = data_dir / "kitti" / "object"
    rig = load_rig(root / "calib" / "000000.txt")
    img = cv2.cvtColor(cv2.imread(str(root / "image_2" / "000000.png")), cv2.COLOR_BGR2RGB)
    pts = np.fromfile(root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    start = rig.camera_from_lidar("cam2", "velodyne")
    best, est, _, _ = profile_edge_offset([EdgeFrame(rig.camera("cam2"), img, pts)], start)
    assert f"(edge offset {best:g})" in res.output
    written = load_rig(out)
    assert np.allclose(written.camera_from_lidar("cam2", "velodyne"), est, atol=1e-9)
    assert not np.allclose(est, start, atol=1e-4)  # it did move


@pytest.mark.data
def test_calib_lidar_restarts_print_the_spread_and_write_the_kept_end(data_dir, tmp_path):
    """`--restarts 2` on KITTI frame 000000: a table of the 3 ends and their spread, and the rig it writes holds
    the kept end of refine_lidar_with_restarts on the same frame (the oracle: the library called directly)."""
    import cv2

    from teleview.calibration.lidar_camera import EdgeFrame, refine_lidar_with_restarts
    from teleview.rig.load import load_rig

    out = tmp_path / "rig.toml"
    res = runner.invoke(app, _kitti_lidar_args(data_dir, "--restarts", "2", "--out", str(out)))
    assert res.exit_code == 0, res.output
    assert "ends from each start" in res.output and "of 3 ends as cheap as the kept one" in res.output
    root = data_dir / "kitti" / "object"
    rig = load_rig(root / "calib" / "000000.txt")
    img = cv2.cvtColor(cv2.imread(str(root / "image_2" / "000000.png")), cv2.COLOR_BGR2RGB)
    pts = np.fromfile(root / "velodyne" / "000000.bin", np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    est, info = refine_lidar_with_restarts(
        [EdgeFrame(rig.camera("cam2"), img, pts)], rig.camera_from_lidar("cam2", "velodyne"), restarts=2
    )
    st = info["spread_translation_m"] * 100
    assert f"the {sum(e['equal'] for e in info['ends'])} of 3 ends" in res.output
    assert f"({st[0]:.2f}, {st[1]:.2f}, {st[2]:.2f}) cm" in res.output
    assert np.allclose(load_rig(out).camera_from_lidar("cam2", "velodyne"), est, atol=1e-9)
    res = runner.invoke(app, _kitti_lidar_args(data_dir, "--restarts", "-1"))
    assert res.exit_code != 0 and "--restarts" in res.output


def test_calib_lidar_rejects_a_bad_edge_offset(data_dir):
    res = runner.invoke(app, _kitti_lidar_args(data_dir, "--edge-offset", "half"))
    assert res.exit_code == 2
    assert "--edge-offset 'half'" in res.output


def _truth_rig(tmp_path, shift_m=0.0):
    """The simulated dolly's exact cameras as a rig of 15 views; optionally camera 1 at position 2 moved up."""
    from teleview.calibration.simulate import DollyConfig, simulate_dolly
    from teleview.rig import CameraSpec, Rig
    from teleview.rig.toml_io import save_rig

    data = simulate_dolly(DollyConfig(n_placements=1))
    cams = {}
    for (c, p), pose in data.world_from_camera.items():
        pose = pose.copy()
        if (c, p) == (1, 2):
            pose[2, 3] += shift_m
        name = f"v{c}{p}"
        cams[name] = CameraSpec(_renamed(data.cameras[c], name, pose))
    save_rig(Rig("dolly-truth", cams), tmp_path / "rig.toml")
    lines = ["column_spacing_m = 0.15", "row_spacing_m = 0.10", "[views]"]
    lines += [f"v{c}{p} = [{c}, {p}]" for c in range(3) for p in range(5)]
    (tmp_path / "grid.toml").write_text("\n".join(lines) + "\n")
    return tmp_path / "rig.toml", tmp_path / "grid.toml"


def _renamed(camera, name, pose):
    import dataclasses

    return dataclasses.replace(camera, name=name, world_from_camera=pose)


def test_calib_assess_a_users_grid_against_its_constraints(tmp_path):
    """Oracle: the exact dolly cameras break no constraint; moving one camera up 2 mm shows as +-2 mm down its
    column."""
    import json

    rig, grid = _truth_rig(tmp_path)
    js = tmp_path / "a.json"
    res = runner.invoke(app, ["calib", "assess", "--rig", str(rig), "--grid", str(grid), "--json", str(js)])
    assert res.exit_code == 0, res.output
    a = json.loads(js.read_text())
    assert a["column_distance_max_abs_error_mm"] < 1e-6 and a["row_distance_max_abs_error_mm"] < 1e-6
    assert a["column_rotation_spread_max_deg"] < 1e-6 and a["row_rotation_max_deg"] < 1e-6
    rig, grid = _truth_rig(tmp_path, shift_m=0.002)
    args = ["calib", "assess", "--rig", str(rig), "--grid", str(grid), "--json", str(js)]
    res = runner.invoke(app, args)
    assert res.exit_code == 2 and "pass --force to replace it" in res.output  # the first answer is kept
    res = runner.invoke(app, [*args, "--force"])
    assert res.exit_code == 0, res.output
    a = json.loads(js.read_text())
    assert abs(a["column_distance_max_abs_error_mm"] - 2.0) < 0.01


def test_calib_assess_bad_grid_is_a_clear_error(tmp_path):
    rig, grid = _truth_rig(tmp_path)
    grid.write_text(grid.read_text().replace("v24 = [2, 4]\n", ""))
    res = runner.invoke(app, ["calib", "assess", "--rig", str(rig), "--grid", str(grid)])
    assert res.exit_code == 2
    assert "the grid is 3x5 but cells [(2, 4)] have no view" in res.output
    res = runner.invoke(app, ["calib", "assess", "--rig", str(rig)])
    assert res.exit_code == 2 and "--rig and --grid go together" in res.output


def test_calib_targetless_bad_input_is_named_before_colmap_runs(tmp_path):
    """Each fault is reported before any SfM work: a known-distance image that is not given, a non-positive
    distance, a grid that does not place every image, too few images."""
    import cv2

    paths = []
    for name in ("cam0@pos0", "cam0@pos1", "cam1@pos0", "cam1@pos1"):
        p = tmp_path / f"{name}.png"
        cv2.imwrite(str(p), np.zeros((8, 8), np.uint8))
        paths.append(str(p))
    base = [
        "calib",
        "targetless",
        *paths,
        "--work",
        str(tmp_path / "colmap"),
        "--out",
        str(tmp_path / "r.toml"),
    ]
    res = runner.invoke(app, [*base, "--known-distance", "cam0@pos0", "cam9@pos1", "0.1"])
    assert res.exit_code == 2 and "'cam9@pos1' is not one of the images" in res.output
    res = runner.invoke(app, [*base, "--known-distance", "cam0@pos0", "cam0@pos1", "0"])
    assert res.exit_code == 2 and "distance must be positive" in res.output
    grid = tmp_path / "grid.toml"
    grid.write_text('column_spacing_m = 0.15\nrow_spacing_m = 0.1\n[views]\n"cam0@pos0" = [0, 0]\n')
    res = runner.invoke(
        app, [*base, "--known-distance", "cam0@pos0", "cam0@pos1", "0.1", "--grid", str(grid)]
    )
    assert res.exit_code == 2 and "grid" in res.output
    from teleview.calibration.targetless import calibrate_targetless

    with pytest.raises(ValueError, match="does not place \\['cam1@pos1'\\]"):
        calibrate_targetless(
            [Path(p) for p in paths],
            tmp_path / "c",
            ("cam0@pos0", "cam0@pos1", 0.1),
            grid={"cam0@pos0": (0, 0), "cam0@pos1": (0, 1), "cam1@pos0": (1, 0)},
        )
    with pytest.raises(ValueError, match="needs a known distance"):
        calibrate_targetless(
            [Path(p) for p in paths], tmp_path / "c", None, grid={Path(p).stem: (0, 0) for p in paths}
        )
    with pytest.raises(ValueError, match="at least 3 images"):
        calibrate_targetless([Path(p) for p in paths[:2]], tmp_path / "c", None)


@pytest.mark.slow
def test_calib_targetless_end_to_end_on_the_rendered_dolly(tmp_path):
    """`teleview calib targetless` with real structure from motion (pycolmap: SIFT, matching, incremental
    mapping; about 40 s here) on the 15 rendered views of the simulated dolly, scaled by the known travel of
    camera 0. Oracle: the simulator's exact camera poses and focal lengths. Measured in
    benchmarks/results/calib_targetless.json: column distance MSE 0.26 mm^2, focal error 0.15 %."""
    from teleview.calibration.simulate import DollyConfig, simulate_dolly
    from teleview.calibration.targetless import render_dolly
    from teleview.rig import load_rig

    cfg = DollyConfig()
    data = simulate_dolly(cfg)
    paths = render_dolly(data, tmp_path / "images")
    last = cfg.n_positions - 1
    travel = last * cfg.dolly_step_m
    out = tmp_path / "rig.toml"
    res = runner.invoke(
        app,
        [
            "calib",
            "targetless",
            *map(str, paths),
            "--known-distance",
            "cam0@pos0",
            f"cam0@pos{last}",
            str(travel),
            "--work",
            str(tmp_path / "colmap"),
            "--out",
            str(out),
        ],
    )
    assert res.exit_code == 0, res.output
    assert f"registered {len(paths)}/{len(paths)} images" in res.output
    rig = load_rig(out)
    assert len(rig.cameras) == len(paths)
    # camera-centre distances against the exact ones (rig.toml is in cam0@pos0's frame: distances are invariant)
    names = sorted(rig.cameras)
    centre = {n: rig.camera(n).centre_in_world for n in names}
    truth = {f"cam{c}@pos{p}": pose[:3, 3] for (c, p), pose in data.world_from_camera.items()}
    errs = [
        np.linalg.norm(centre[a] - centre[b]) - np.linalg.norm(truth[a] - truth[b])
        for i, a in enumerate(names)
        for b in names[i + 1 :]
    ]
    assert np.sqrt(np.mean(np.square(errs))) < 0.002  # 2 mm over baselines of 0.1-0.5 m
    # the known distance holds exactly
    d = np.linalg.norm(centre["cam0@pos0"] - centre[f"cam0@pos{last}"])
    assert d == pytest.approx(travel, rel=1e-6)
    # focal lengths of every view within 1 % of the truth
    for n in names:
        c = int(n[3])
        assert rig.camera(n).fx == pytest.approx(data.cameras[c].fx, rel=0.01)
