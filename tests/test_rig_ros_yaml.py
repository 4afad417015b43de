"""ROS camera_info YAML and Kalibr camchain YAML, read and written, against reference files from those tools' docs.

References (typed in by hand from the published pages):
- ROS camera_info: the file ``camera_calibration``'s monocular tutorial writes (as posted in ethz-asl/
  hand_eye_calibration issue 76, an Orbbec Astra), in the layout of camera_calibration_parsers' parse_yml.cpp.
- Kalibr: cam0 of the example chain.yaml on the Kalibr wiki page "Yaml formats" (ethz-asl/kalibr), its cam1 (an
  ``omni`` camera, which teleview refuses by name), and a two-camera pinhole/equidistant stereo chain laid out as
  that page describes (T_cn_cnm1 = camera n from camera n-1).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from ruamel.yaml import YAML
from typer.testing import CliRunner

from teleview.cli.main import app
from teleview.rig import RigError, kalibr_camchain_yaml, load_rig, read_kalibr_rig, save_rig
from teleview.rig.load import rig_format
from teleview.rig.ros_yaml import camera_info_yaml, read_camera_info, with_camera_info

CAMERA_INFO = """\
image_width: 640
image_height: 480
camera_name: rgb_Astra_Orbbec
camera_matrix:
  rows: 3
  cols: 3
  data: [526.6908296825479, 0, 312.3333507245396, 0, 525.7542623070541, 246.2279496394374, 0, 0, 1]
distortion_model: plumb_bob
distortion_coefficients:
  rows: 1
  cols: 5
  data: [0.01864117263397289, -0.0807953154457166, 0.0006701578887838996, -0.001800282263098739, 0]
rectification_matrix:
  rows: 3
  cols: 3
  data: [1, 0, 0, 0, 1, 0, 0, 0, 1]
projection_matrix:
  rows: 3
  cols: 4
  data: [516.2001953125, 0, 310.3634868958034, 0, 0, 514.0494995117188, 246.8852026000968, 0, 0, 0, 1, 0]
"""

KALIBR_WIKI = """\
cam0:
  camera_model: pinhole
  intrinsics: [461.629, 460.152, 362.680, 246.049]
  distortion_model: radtan
  distortion_coeffs: [-0.27695497, 0.06712482, 0.00087538, 0.00011556]
  T_cam_imu:
  - [0.01779318, 0.99967549,-0.01822936, 0.07008565]
  - [-0.9998017, 0.01795239, 0.00860714,-0.01771023]
  - [0.00893160, 0.01807260, 0.99979678, 0.00399246]
  - [0.0, 0.0, 0.0, 1.0]
  timeshift_cam_imu: -8.121e-05
  rostopic: /cam0/image_raw
  resolution: [752, 480]
"""

KALIBR_OMNI = (
    KALIBR_WIKI
    + """\
cam1:
  camera_model: omni
  intrinsics: [0.80065662, 833.006, 830.345, 373.850, 253.749]
  distortion_model: radtan
  distortion_coeffs: [-0.33518750, 0.13211436, 0.00055967, 0.00057686]
  T_cn_cnm1:
  - [ 0.99998854, 0.00216014, 0.00427195,-0.11003785]
  - [-0.00221074, 0.99992702, 0.01187697, 0.00045792]
  - [-0.00424598,-0.01188627, 0.99992034, -0.00064487]
  - [0.0, 0.0, 0.0, 1.0]
  rostopic: /cam1/image_raw
  resolution: [752, 480]
"""
)

KALIBR_STEREO = """\
cam0:
  camera_model: pinhole
  intrinsics: [461.629, 460.152, 362.680, 246.049]
  distortion_model: equidistant
  distortion_coeffs: [-0.01316, 0.05008, -0.04506, 0.01241]
  resolution: [752, 480]
  rostopic: /cam0/image_raw
  cam_overlaps: [1]
cam1:
  camera_model: pinhole
  intrinsics: [458.655, 457.296, 367.215, 248.375]
  distortion_model: equidistant
  distortion_coeffs: [-0.01353, 0.05274, -0.04979, 0.01355]
  resolution: [752, 480]
  rostopic: /cam1/image_raw
  T_cn_cnm1:
  - [ 0.99998,  0.00226,  0.00520, -0.11016]
  - [-0.00225,  0.99999, -0.00373,  0.00007]
  - [-0.00521,  0.00372,  0.99998,  0.00025]
  - [ 0.00000,  0.00000,  0.00000,  1.00000]
  cam_overlaps: [0]
"""


def _yaml(text: str):
    return YAML(typ="safe", pure=True).load(text)


def _write(tmp_path, name, text):
    p = tmp_path / name
    p.write_text(text)
    return p


def test_camera_info_reads_k_and_d_of_the_raw_image(tmp_path):
    path = _write(tmp_path, "astra.yaml", CAMERA_INFO)
    assert rig_format(path) == "camera-info"
    cam = read_camera_info(path)
    ref = _yaml(CAMERA_INFO)
    assert cam.name == "rgb_Astra_Orbbec" and cam.size == (640, 480) and cam.model == "pinhole"
    np.testing.assert_array_equal(
        cam.K.ravel(), ref["camera_matrix"]["data"]
    )  # K, not P (the rectified image)
    np.testing.assert_array_equal(cam.dist, ref["distortion_coefficients"]["data"])
    rig = load_rig(path)
    assert list(rig.cameras) == ["rgb_Astra_Orbbec"]
    # projection with these K, D is OpenCV's (the ROS plumb_bob model is OpenCV's distortion)
    pts = np.array([[0.3, -0.2, 2.0], [-0.5, 0.4, 3.0], [0.0, 0.0, 1.0]])
    ours, _ = cam.project_camera_points(pts)
    cv, _ = cv2.projectPoints(pts, np.zeros(3), np.zeros(3), cam.K, cam.dist)
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-9)


def test_camera_info_written_as_ros_writes_it_and_read_back(tmp_path):
    cam = read_camera_info(_write(tmp_path, "astra.yaml", CAMERA_INFO))
    text = camera_info_yaml(cam)
    got, ref = _yaml(text), _yaml(CAMERA_INFO)
    assert list(got) == list(ref)  # the keys, in parse_yml.cpp's order
    for key in ("image_width", "image_height", "camera_name", "distortion_model"):
        assert got[key] == ref[key]
    for key in ("camera_matrix", "distortion_coefficients", "rectification_matrix"):
        assert got[key] == ref[key], key
    assert got["projection_matrix"]["data"] == [*cam.K[0], 0, *cam.K[1], 0, *cam.K[2], 0]
    back = read_camera_info(_write(tmp_path, "back.yaml", text))
    np.testing.assert_array_equal(back.K, cam.K)
    np.testing.assert_array_equal(back.dist, cam.dist)


def test_kalibr_wiki_camera_and_refusal_of_omni(tmp_path):
    path = _write(tmp_path, "camchain.yaml", KALIBR_WIKI)
    assert rig_format(path) == "kalibr"
    rig = load_rig(path)
    cam = rig.camera("cam0")
    np.testing.assert_allclose([cam.fx, cam.fy, cam.cx, cam.cy], [461.629, 460.152, 362.680, 246.049])
    np.testing.assert_allclose(
        cam.dist, [-0.27695497, 0.06712482, 0.00087538, 0.00011556]
    )  # radtan = k1 k2 p1 p2
    assert cam.model == "pinhole" and cam.size == (752, 480)
    assert rig.cameras["cam0"].clock_offset_ns == round(-8.121e-05 * 1e9)
    # rig frame at cam0 with the rig's axes: the optical axis (camera z) is the rig's x
    np.testing.assert_allclose(cam.world_from_camera[:3, 2], [1, 0, 0], atol=1e-15)
    with pytest.raises(RigError, match=r"cam1\.camera_model: 'omni'"):
        read_kalibr_rig(_write(tmp_path, "omni.yaml", KALIBR_OMNI))


def test_kalibr_stereo_chain_gives_each_camera_from_the_one_before(tmp_path):
    rig = read_kalibr_rig(_write(tmp_path, "stereo.yaml", KALIBR_STEREO), names=["left", "right"])
    left, right = rig.camera("left"), rig.camera("right")
    assert left.model == right.model == "fisheye"  # Kalibr's equidistant is OpenCV's fisheye model
    np.testing.assert_allclose(right.dist, [-0.01353, 0.05274, -0.04979, 0.01355])
    t_file = np.array(_yaml(KALIBR_STEREO)["cam1"]["T_cn_cnm1"])
    right_from_left = right.camera_from_world @ left.world_from_camera
    np.testing.assert_allclose(right_from_left, t_file, atol=5e-5)  # the file's 5 digits, made orthonormal
    # the wrong reading (T_cn_cnm1 as cam0 from cam1) would put the right camera 0.11 m to the left
    centre_in_left = (left.camera_from_world @ np.append(right.centre_in_world, 1))[:3]
    assert centre_in_left[0] == pytest.approx(0.11016, abs=1e-4)  # +x: to the right of the left camera
    # OpenCV's fisheye projection is the oracle for the equidistant model
    pts = np.array([[0.4, -0.3, 1.5], [-1.0, 0.6, 2.0]])
    ours, _ = right.project_camera_points(pts)
    cv, _ = cv2.fisheye.projectPoints(pts.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), right.K, right.dist)
    np.testing.assert_allclose(ours, cv.reshape(-1, 2), atol=1e-6)


def test_kalibr_export_round_trip_and_limits(tmp_path):
    src = read_kalibr_rig(_write(tmp_path, "stereo.yaml", KALIBR_STEREO))
    text = kalibr_camchain_yaml(src)
    got = _yaml(text)
    assert list(got) == ["cam0", "cam1"] and "T_cn_cnm1" not in got["cam0"]
    ref = _yaml(KALIBR_STEREO)
    for k in ("camera_model", "intrinsics", "distortion_model", "distortion_coeffs", "resolution"):
        assert got["cam1"][k] == ref["cam1"][k], k
    np.testing.assert_allclose(got["cam1"]["T_cn_cnm1"], ref["cam1"]["T_cn_cnm1"], atol=5e-5)
    back = read_kalibr_rig(_write(tmp_path, "back.yaml", text))
    for name in ("cam0", "cam1"):
        np.testing.assert_allclose(
            back.camera(name).world_from_camera, src.camera(name).world_from_camera, atol=1e-12
        )
    # a k3 term has no place in Kalibr's radtan
    info = read_camera_info(
        _write(tmp_path, "k3.yaml", CAMERA_INFO.replace("-0.001800282263098739, 0]", "-0.0018, 0.2]"))
    )
    rig = load_rig(tmp_path / "k3.yaml")
    assert info.dist[4] == 0.2
    with pytest.raises(RigError, match="beyond k1, k2, p1, p2"):
        kalibr_camchain_yaml(rig)


@pytest.mark.parametrize(
    ("text", "match"),
    [
        (
            CAMERA_INFO.replace("rows: 3\n  cols: 3\n  data: [526", "rows: 2\n  cols: 3\n  data: [526", 1),
            "camera_matrix",
        ),
        (CAMERA_INFO.replace("plumb_bob", "ocam"), "distortion_model"),
        (CAMERA_INFO.replace("image_width: 640", "image_width: -4"), "image_width"),
        (KALIBR_STEREO.replace("[ 0.99998,  0.00226", "[ 0.5,  0.00226"), r"cam1\.T_cn_cnm1: not a rigid"),
        (
            KALIBR_STEREO.replace("resolution: [752, 480]\n  rostopic: /cam1", "rostopic: /cam1"),
            r"cam1\.resolution",
        ),
        (KALIBR_WIKI.replace("radtan", "fov"), r"cam0\.distortion_model"),
        ("cam0: [unclosed\n  intrinsics: 1", "not valid YAML"),
    ],
)
def test_malformed_files_name_the_file_and_field(tmp_path, text, match):
    path = _write(tmp_path, "bad.yaml", text)
    with pytest.raises(RigError, match=match) as err:
        load_rig(path) if rig_format(path) != "opencv" else read_kalibr_rig(path)
    assert str(path) in str(err.value)


def test_cli_import_and_export(tmp_path):
    run = CliRunner().invoke
    chain = _write(tmp_path, "stereo.yaml", KALIBR_STEREO)
    out = tmp_path / "rig.toml"
    res = run(app, ["rig", "import", str(chain), "--out", str(out)])
    assert res.exit_code == 0, res.output
    assert sorted(load_rig(out).cameras) == ["cam0", "cam1"]
    res = run(app, ["rig", "import", str(chain), "--out", str(out)])
    assert res.exit_code == 2 and "--force" in res.stderr
    # camera_info intrinsics into the rig's cam1, its pose kept
    info = camera_info_yaml(read_camera_info(_write(tmp_path, "a.yaml", CAMERA_INFO), "cam1"))
    info_path = _write(tmp_path, "cam1.yaml", info)
    merged = tmp_path / "merged.toml"
    res = run(app, ["rig", "import", str(info_path), "--into", str(out), "--out", str(merged)])
    assert res.exit_code == 0, res.output
    m, r = load_rig(merged), load_rig(out)
    assert m.camera("cam1").size == (640, 480) and m.camera("cam1").fx == pytest.approx(526.6908296825479)
    np.testing.assert_allclose(m.camera("cam1").world_from_camera, r.camera("cam1").world_from_camera)
    res = run(app, ["rig", "import", str(info_path), str(chain), "--out", str(tmp_path / "x.toml")])
    assert res.exit_code == 2 and "--into" in res.stderr
    # export: Kalibr, and camera_info per camera into a folder
    res = run(app, ["rig", "export", str(out), "--format", "kalibr", "--out", str(tmp_path / "chain.yaml")])
    assert res.exit_code == 0, res.output
    np.testing.assert_allclose(
        _yaml((tmp_path / "chain.yaml").read_text())["cam1"]["T_cn_cnm1"],
        _yaml(KALIBR_STEREO)["cam1"]["T_cn_cnm1"],
        atol=5e-5,
    )
    res = run(
        app, ["rig", "export", str(merged), "--format", "camera-info", "--out", str(tmp_path / "infos")]
    )
    assert res.exit_code == 0, res.output
    assert sorted(p.name for p in (tmp_path / "infos").iterdir()) == ["cam0.yaml", "cam1.yaml"]
    assert read_camera_info(tmp_path / "infos" / "cam1.yaml").fx == pytest.approx(526.6908296825479)
    res = run(app, ["rig", "export", str(out), "--format", "colmap", "--out", str(tmp_path / "c")])
    assert res.exit_code == 2 and "--format must be" in res.stderr
    res = run(
        app,
        [
            "rig",
            "export",
            str(out),
            "--format",
            "kalibr",
            "--camera",
            "nope",
            "--out",
            str(tmp_path / "n.yaml"),
        ],
    )
    assert res.exit_code == 2 and "nope" in res.stderr


def test_save_of_an_imported_rig_is_exact(tmp_path):
    rig = read_kalibr_rig(_write(tmp_path, "s.yaml", KALIBR_STEREO))
    save_rig(rig, tmp_path / "r.toml")
    back = load_rig(tmp_path / "r.toml")
    for n in rig.cameras:
        np.testing.assert_allclose(back.camera(n).K, rig.camera(n).K)
        np.testing.assert_allclose(
            back.camera(n).world_from_camera, rig.camera(n).world_from_camera, atol=1e-12
        )
    assert with_camera_info(rig, []).cameras.keys() == rig.cameras.keys()
