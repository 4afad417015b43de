"""rig.toml: exact round trip, the three rotation forms against OpenCV and SciPy, the examples, and bad files."""

from __future__ import annotations

import itertools
from pathlib import Path

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from teleview.geometry import (
    FISHEYE,
    PINHOLE,
    CameraModel,
    as_transform,
    rotation_from_rpy_deg,
    rotation_from_rvec,
    rpy_deg_from_rotation,
    transform_points,
)
from teleview.rig import (
    Box,
    CameraSpec,
    LidarSpec,
    Rig,
    RigError,
    load_rig,
    rig_from_toml,
    rig_to_toml,
    save_rig,
)

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"


def _pose(rng) -> np.ndarray:
    return as_transform(rotation_from_rvec(rng.normal(size=3)), rng.normal(size=3) * 3)


def _random_rig(rng) -> Rig:
    cams = {}
    for name, model, ndist in [
        ("a", PINHOLE, 5),
        ("b", PINHOLE, 8),
        ("c", PINHOLE, 12),
        ("d", FISHEYE, 4),
        ("e", PINHOLE, 0),
    ]:
        k = np.array(
            [
                [rng.uniform(300, 2000), rng.normal() * 0.3, rng.uniform(300, 700)],
                [0, rng.uniform(300, 2000), rng.uniform(200, 500)],
                [0, 0, 1],
            ]
        )
        cam = CameraModel(name, 1280, 720, k, rng.normal(size=ndist) * 0.01, _pose(rng), model)
        cams[name] = CameraSpec(
            cam,
            rate_hz=rng.uniform(5, 60),
            clock_offset_ns=int(rng.integers(-(10**12), 10**12)),
            line_time_ns=rng.uniform(0, 5e4),
        )
    lidars = {
        "full": LidarSpec(
            "full",
            _pose(rng),
            rate_hz=rng.uniform(5, 20),
            clock_offset_ns=-123456789,
            beams=64,
            columns=1024,
            vertical_fov_deg=(-22.5 + rng.normal(), 22.5),
            max_range_m=rng.uniform(50, 200),
        ),
        "bare": LidarSpec("bare", _pose(rng)),
    }
    occ = {"boom": Box("boom", _pose(rng), tuple(rng.uniform(0.1, 5, size=3)))}
    return Rig(name='random rig "quoted" ä', cameras=cams, lidars=lidars, occluders=occ)


def assert_rigs_identical(a: Rig, b: Rig) -> None:
    assert a.name == b.name
    assert list(a.cameras) == list(b.cameras) and list(a.lidars) == list(b.lidars)
    assert list(a.occluders) == list(b.occluders)
    for name, spec in a.cameras.items():
        other = b.cameras[name]
        for attr in ("K", "dist", "world_from_camera"):
            np.testing.assert_array_equal(
                getattr(spec.model, attr), getattr(other.model, attr), err_msg=f"{name}.{attr}"
            )
        assert (spec.model.width, spec.model.height, spec.model.model) == (
            other.model.width,
            other.model.height,
            other.model.model,
        )
        assert (spec.rate_hz, spec.clock_offset_ns, spec.line_time_ns) == (
            other.rate_hz,
            other.clock_offset_ns,
            other.line_time_ns,
        )
    for name, spec in a.lidars.items():
        other = b.lidars[name]
        np.testing.assert_array_equal(spec.rig_from_lidar, other.rig_from_lidar)
        for attr in ("rate_hz", "clock_offset_ns", "beams", "columns", "vertical_fov_deg", "max_range_m"):
            assert getattr(spec, attr) == getattr(other, attr), attr
    for name, box in a.occluders.items():
        np.testing.assert_array_equal(box.rig_from_box, b.occluders[name].rig_from_box)
        assert box.size_m == b.occluders[name].size_m


def test_round_trip_is_exact(rng):
    rig = _random_rig(rng)
    text = rig_to_toml(rig)
    assert_rigs_identical(rig, rig_from_toml(text))
    # and writing again gives the same text (a fixed point)
    assert rig_to_toml(rig_from_toml(text)) == text


def test_save_and_load_rig(tmp_path, rng):
    rig = _random_rig(rng)
    path = save_rig(rig, tmp_path / "my.rig.toml")
    assert_rigs_identical(rig, load_rig(path))


def test_rotation_rvec_form_matches_cv2_rodrigues(rng):
    rvec = [float(x) for x in rng.normal(size=3)]
    text = _minimal(
        pose=f"translation_m = [1, 2, 3]\nrotation_rvec_rad = [{rvec[0]!r}, {rvec[1]!r}, {rvec[2]!r}]"
    )
    pose = rig_from_toml(text).camera("c").world_from_camera
    expected, _ = cv2.Rodrigues(np.array(rvec))  # oracle: OpenCV's Rodrigues
    np.testing.assert_allclose(pose[:3, :3], expected, atol=1e-14)
    np.testing.assert_array_equal(pose[:3, 3], [1, 2, 3])


def test_rotation_rpy_form_matches_scipy_intrinsic_zyx():
    roll, pitch, yaw = 12.5, -33.0, 141.0
    text = _minimal(pose=f"translation_m = [0, 0, 0]\nrotation_rpy_deg = [{roll}, {pitch}, {yaw}]")
    r = rig_from_toml(text).camera("c").world_from_camera[:3, :3]
    # oracle: SciPy, intrinsic z-y'-x'' (yaw, then pitch, then roll)
    np.testing.assert_allclose(
        r, Rotation.from_euler("ZYX", [yaw, pitch, roll], degrees=True).as_matrix(), atol=1e-14
    )
    np.testing.assert_allclose(rpy_deg_from_rotation(r), (roll, pitch, yaw), atol=1e-12)
    # a level camera looking along rig +x (docs/rig-format.md): camera z -> rig x, camera x -> rig -y, y -> -z
    np.testing.assert_allclose(
        rotation_from_rpy_deg(-90, 0, -90), [[0, 0, 1], [-1, 0, 0], [0, -1, 0]], atol=1e-15
    )


def test_examples_load_and_round_trip():
    files = sorted(EXAMPLES.glob("*.rig.toml"))
    assert len(files) >= 2
    for f in files:
        rig = load_rig(f)
        assert_rigs_identical(rig, rig_from_toml(rig_to_toml(rig), source=str(f)))


def test_example_stereo_lidar():
    rig = load_rig(EXAMPLES / "stereo_lidar.rig.toml")
    assert sorted(rig.cameras) == ["left", "right"] and list(rig.lidars) == ["lidar"]
    baseline = rig.camera("left").centre_in_world - rig.camera("right").centre_in_world
    np.testing.assert_allclose(baseline, [0, 0.12, 0], atol=1e-15)
    # a point 10 m ahead at camera height lands on the principal point's row, with the stereo disparity f·B/Z
    p = np.array([[10.0, 0.0, 1.5]])
    ul, _ = rig.camera("left").project(p)
    ur, _ = rig.camera("right").project(p)
    assert ul[0, 1] == pytest.approx(359.5, abs=1e-4)  # p1 = 0.0004 moves it by fy * p1 * x^2 ~ 1e-5 px
    lidar = rig.lidar("lidar")
    assert (lidar.beams, lidar.columns, lidar.vertical_fov_deg) == (64, 1024, (-22.5, 22.5))
    assert rig.cameras["right"].clock_offset_ns == 120000
    # undistorted disparity: the distortion at these normalised coordinates is tiny but not zero; compare ideal
    assert ul[0, 0] - ur[0, 0] == pytest.approx(1000.0 * 0.12 / 10.0, rel=1e-3)


def test_example_boom_occludes_camera_a():
    rig = load_rig(EXAMPLES / "loader_boom.rig.toml")
    boom = rig.occluders["boom"]
    corners = np.array(list(itertools.product(*[(-s / 2, s / 2) for s in boom.size_m])))
    in_rig = transform_points(boom.rig_from_box, corners)
    assert boom.contains(transform_points(boom.rig_from_box, corners * 0.99)).all()
    centre_px, depth = rig.camera("cam_a").project(boom.rig_from_box[:3, 3][None])
    assert depth[0] > 0 and rig.camera("cam_a").in_image(centre_px).all()
    px, depth = rig.camera("cam_a").project(in_rig)
    assert (depth > 0).all() and rig.camera("cam_a").in_image(px).sum() >= 4
    assert rig.cameras["cam_a"].line_time_ns == 29000.0


# -- malformed --------------------------------------------------------------------------------------------------
BASE_CAMERA = {
    "width": "640",
    "height": "480",
    "fx": "500.0",
    "fy": "500.0",
    "cx": "319.5",
    "cy": "239.5",
    "distortion_model": '"opencv"',
    "distortion": "[0.1, -0.05, 0.0, 0.0, 0.01]",
}
BASE_POSE = "translation_m = [0.0, 0.0, 1.0]\nrotation_rpy_deg = [-90.0, 0.0, -90.0]"


def _minimal(
    camera: dict | None = None, pose: str = BASE_POSE, head: str | None = None, extra: str = ""
) -> str:
    fields = dict(BASE_CAMERA)
    for k, v in (camera or {}).items():
        if v is None:
            fields.pop(k, None)
        else:
            fields[k] = v
    head = 'format = "teleview-rig"\nversion = 1\nname = "t"\n' if head is None else head
    body = "\n".join(f"{k} = {v}" for k, v in fields.items())
    return f"{head}\n[cameras.c]\n{body}\n\n[cameras.c.rig_from_camera]\n{pose}\n{extra}"


LIDAR = "\n[lidars.l]\nbeams = 64\n\n[lidars.l.rig_from_lidar]\ntranslation_m = [0, 0, 2]\nrotation_rpy_deg = [0, 0, 0]\n"


@pytest.mark.parametrize(
    "text, fragments",
    [
        (_minimal({"fxx": "500.0"}), ["cameras.c.fxx: unknown key in [cameras.c]", "did you mean 'fx'?"]),
        (
            _minimal({"distortion_modle": '"opencv"'}),
            ["cameras.c.distortion_modle: unknown key", "did you mean 'distortion_model'"],
        ),
        (
            _minimal(head='format = "teleview-rig"\nversion = 1\ncamera_count = 2\n'),
            ["camera_count: unknown key in the top level"],
        ),
        (
            _minimal(pose="translation_m = [0, 0, 1]\nrotation_rpy_deg = [0, 0, 0]\nrotaton_matrix = 1"),
            ["rig_from_camera.rotaton_matrix: unknown key", "did you mean 'rotation_matrix'"],
        ),
        (_minimal({"fx": None}), ["cameras.c.fx: expected a number, which is missing"]),
        (_minimal({"width": None}), ["cameras.c.width: expected an integer, which is missing"]),
        (_minimal({"fy": '"five hundred"'}), ["cameras.c.fy: expected a number, got 'five hundred'"]),
        (_minimal({"fy": "-500.0"}), ["cameras.c.fy: expected a positive number, got -500.0"]),
        (_minimal({"width": "640.5"}), ["cameras.c.width: expected an integer, got 640.5"]),
        (_minimal({"rate_hz": "0"}), ["cameras.c.rate_hz: expected a positive number"]),
        (_minimal({"clock_offset_ns": "1.5"}), ["cameras.c.clock_offset_ns: expected an integer, got 1.5"]),
        (
            _minimal({"distortion": "[0.1, 0.2, 0.3]"}),
            ["cameras.c.distortion: expected 0 or 4 or 5 or 8 or 12 coefficients", "got 3"],
        ),
        (
            _minimal({"distortion_model": '"fisheye"'}),
            ["cameras.c.distortion_model: expected one of 'opencv', 'opencv_fisheye', got 'fisheye'"],
        ),
        (
            _minimal({"distortion_model": '"opencv_fisheye"'}),
            ["cameras.c.distortion: expected 0 or 4 coefficients", "k1 k2 k3 k4"],
        ),
        (
            _minimal({"distortion": '[0.1, "x", 0, 0]'}),
            ["cameras.c.distortion[1]: expected a number, got 'x'"],
        ),
        (
            _minimal(pose="translation_m = [0, 1]\nrotation_rpy_deg = [0, 0, 0]"),
            ["rig_from_camera.translation_m: expected 3 numbers, got 2"],
        ),
        (
            _minimal(pose="rotation_rpy_deg = [0, 0, 0]"),
            ["rig_from_camera.translation_m: expected a list of 3 numbers, which is missing"],
        ),
        (
            _minimal(pose="translation_m = [0, 0, 1]"),
            ["rig_from_camera: expected exactly one rotation", "got 0"],
        ),
        (
            _minimal(
                pose="translation_m = [0, 0, 1]\nrotation_rpy_deg = [0, 0, 0]\nrotation_rvec_rad = [0, 0, 0]"
            ),
            ["got 2 (rotation_rvec_rad, rotation_rpy_deg)"],
        ),
        (
            _minimal(pose="translation_m = [0, 0, 1]\nrotation_matrix = [[1, 0, 0], [0, 1, 0], [0, 0.1, 1]]"),
            ["rig_from_camera.rotation_matrix: expected a rotation matrix", "max |R R^T - I|"],
        ),
        (
            _minimal(pose="translation_m = [0, 0, 1]\nrotation_matrix = [[1, 0, 0], [0, 1, 0], [0, 0, -1]]"),
            ["rotation_matrix: expected a rotation matrix", "det(R) = -1"],
        ),
        (
            _minimal(pose="translation_m = [0, 0, 1]\nrotation_matrix = [1, 0, 0, 0, 1, 0, 0, 0, 1]"),
            ["rotation_matrix: expected three rows of three numbers"],
        ),
        (
            _minimal(pose="translation_m = [0, 0, 1]\nrotation_matrix = [[1, 0], [0, 1, 0], [0, 0, 1]]"),
            ["rotation_matrix: expected 3 numbers, got 2"],
        ),
        (_minimal(head='format = "teleview-rig"\nversion = 2\n'), ["version: expected 1", "got 2"]),
        (_minimal(head="version = 1\n"), ['format: expected format = "teleview-rig"', "which is missing"]),
        (_minimal(head='format = "teleview-rig"\n'), ["version: expected version = 1, which is missing"]),
        (
            _minimal(
                extra="[occluders.boom]\nsize_m = [1.0, 0.0, 1.0]\n[occluders.boom.rig_from_box]\n"
                + BASE_POSE
            ),
            ["occluders.boom.size_m: expected three positive lengths"],
        ),
        (
            _minimal(extra="[occluders.boom]\nsize_m = [1.0, 1.0, 1.0]\n"),
            ["occluders.boom.rig_from_box: expected a table", "missing"],
        ),
        (
            _minimal(extra=LIDAR.replace("beams = 64", "beams = 0")),
            ["lidars.l.beams: expected a positive integer, got 0"],
        ),
        (
            _minimal(extra=LIDAR.replace("beams = 64", "vertical_fov_deg = [10.0, -10.0]")),
            ["lidars.l.vertical_fov_deg: expected [lowest, highest]"],
        ),
        (
            _minimal(extra=LIDAR.replace("beams = 64", "beam = 64")),
            ["lidars.l.beam: unknown key in [lidars.l]", "did you mean 'beams'"],
        ),
        (
            _minimal(extra=LIDAR.replace("[lidars.l]", "[lidars.c]").replace("lidars.l.", "lidars.c.")),
            ["sensor names must be unique", "['c']"],
        ),
        (
            'format = "teleview-rig"\nversion = 1\n',
            ["cameras: expected at least one [cameras.NAME] or [lidars.NAME] section"],
        ),
        ('format = "teleview-rig"\nversion = 1\ncameras = 3\n', ["cameras: expected a table, got 3"]),
        ('format = "teleview-rig"\n[cameras.c\nwidth = 1\n', ["not valid TOML", "line 2"]),
        ("  \n\n", ["empty file: expected a rig description"]),
    ],
)
def test_malformed_rig_toml(tmp_path, text, fragments):
    path = tmp_path / "bad.rig.toml"
    path.write_text(text)
    with pytest.raises(RigError) as err:
        load_rig(path)
    msg = str(err.value)
    assert msg.startswith(str(path) + ": "), msg
    for f in fragments:
        assert f in msg, msg


def test_minimal_file_is_valid_and_defaults_documented():
    rig = rig_from_toml(_minimal(), source="x.toml")
    spec = rig.cameras["c"]
    assert (spec.rate_hz, spec.clock_offset_ns, spec.line_time_ns) == (25.0, 0, 0.0)
    assert rig.camera("c").K[0, 1] == 0.0
    lidar = rig_from_toml(_minimal(extra=LIDAR)).lidar("l")
    assert (lidar.rate_hz, lidar.columns, lidar.vertical_fov_deg, lidar.max_range_m) == (
        10.0,
        None,
        None,
        None,
    )


def test_file_not_found_and_not_utf8(tmp_path):
    with pytest.raises(RigError, match=r"missing\.rig\.toml: file not found"):
        load_rig(tmp_path / "missing.rig.toml")
    binary = tmp_path / "bin.toml"
    binary.write_bytes(b"\xff\xfe\x00garbage")
    with pytest.raises(RigError, match=r"bin\.toml: not UTF-8 text"):
        load_rig(binary)


def test_string_source_named_in_errors():
    with pytest.raises(RigError, match=r"^<string>: cameras\.c\.fx: expected a number, which is missing"):
        rig_from_toml(_minimal({"fx": None}))
    with pytest.raises(RigError, match=r"^robot\.toml: "):
        rig_from_toml(_minimal({"fx": None}), source="robot.toml")


def test_writer_refuses_what_it_cannot_write_exactly():
    k = np.array([[500.0, 0, 320], [0.5, 500, 240], [0, 0, 1]])
    rig = Rig(cameras={"c": CameraSpec(CameraModel("c", 640, 480, k))})
    with pytest.raises(
        RigError, match=r"camera 'c': K must be \[\[fx, skew, cx\], \[0, fy, cy\], \[0, 0, 1\]\]"
    ):
        rig_to_toml(rig)


@pytest.mark.parametrize(
    "rpy, view_dir, down_dir",
    [
        ((-90, 0, -90), [1, 0, 0], [0, 0, -1]),  # level, forward
        ((-120, 0, -90), [np.cos(np.radians(30)), 0, -0.5], None),  # forward, tilted down 30 degrees
        ((-90, 0, -60), [np.cos(np.radians(30)), 0.5, 0], [0, 0, -1]),  # level, panned left 30 degrees
        ((-90, 0, 90), [-1, 0, 0], [0, 0, -1]),  # level, backward
    ],
)
def test_documented_camera_orientations(rpy, view_dir, down_dir):
    """The orientation table of docs/rig-format.md: camera z (view) and y (image down) in the rig frame."""
    r = rotation_from_rpy_deg(*rpy)
    np.testing.assert_allclose(r[:, 2], view_dir, atol=1e-12)
    if down_dir is not None:
        np.testing.assert_allclose(r[:, 1], down_dir, atol=1e-12)


def test_load_rig_dispatch(tmp_path):
    from teleview.rig.load import rig_format

    toml = tmp_path / "described"
    toml.write_text(_minimal())
    assert rig_format(toml) == "rig.toml" and list(load_rig(toml).cameras) == ["c"]
    kitti = tmp_path / "frame.calib"
    kitti.write_text(
        "".join(f"P{i}: 700 0 600 0 0 700 180 0 0 0 1 0\n" for i in range(4))
        + "R0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n"
    )
    assert rig_format(kitti) == "kitti-object" and sorted(load_rig(kitti).cameras) == [
        "cam0",
        "cam1",
        "cam2",
        "cam3",
    ]
    unknown = tmp_path / "notes.txt"
    unknown.write_text("hello\n")
    with pytest.raises(RigError, match=r"notes\.txt: unknown rig format: expected a \.toml rig description"):
        load_rig(unknown)
    empty = tmp_path / "empty.dat"
    empty.write_text("")
    with pytest.raises(RigError, match=r"empty\.dat: empty file"):
        load_rig(empty)
    with pytest.raises(RigError, match=r"neither a KITTI raw calibration folder"):
        load_rig(tmp_path)
    with pytest.raises(RigError, match=r"rig\.toml takes no reader options"):
        load_rig(toml.rename(tmp_path / "x.toml"), rectified=True)
