"""ROS 2 bags as a source: bags written here with rosbags' own writer (sqlite3 and MCAP storage), read back through
``ros2:PATH``; every frame, scan, timestamp and the rig compared with what was written."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest
from rosbags.highlevel import AnyReader
from rosbags.rosbag2 import StoragePlugin, Writer
from rosbags.typesys import Stores, get_typestore
from scipy.spatial.transform import Rotation

from teleview.sensors import Frame, Scan
from teleview.sensors.ros2_bag import Ros2BagError, Ros2BagSource
from teleview.sources import SourceSpecError, open_source

TS = get_typestore(Stores.ROS2_HUMBLE)
T0_NS = 1_700_000_000_123_456_789
W, H = 64, 48
K_FRONT = [50.0, 0.0, 31.5, 0.0, 52.0, 23.5, 0.0, 0.0, 1.0]
D_FRONT = [-0.1, 0.02, 0.001, -0.002, 0.0]
K_SIDE = [40.0, 0.0, 30.0, 0.0, 40.0, 22.0, 0.0, 0.0, 1.0]
D_SIDE = [0.01, -0.02, 0.003, -0.001]
# base_link -> front optical frame: 1.2 m forward, 0.1 m left, 0.9 m up, looking forward (optical from body axes)
FRONT_T = (1.2, 0.1, 0.9)
FRONT_Q = Rotation.from_matrix(np.array([[0.0, 0, 1], [-1, 0, 0], [0, -1, 0]])).as_quat()  # x, y, z, w
LIDAR_T = (0.3, 0.0, 1.8)
LIDAR_Q = Rotation.from_euler("z", 10, degrees=True).as_quat()
SIDE_MOUNT_T = (0.0, -0.5, 1.0)
SIDE_MOUNT_Q = Rotation.from_euler("z", -90, degrees=True).as_quat()
SIDE_OPT_Q = FRONT_Q

M = TS.types
Header, Time = M["std_msgs/msg/Header"], M["builtin_interfaces/msg/Time"]


def _header(t_ns: int, frame: str):
    return Header(stamp=Time(sec=t_ns // 10**9, nanosec=t_ns % 10**9), frame_id=frame)


def _tf(parent: str, child: str, t, q, stamp_ns: int):
    g = TS.types
    return g["geometry_msgs/msg/TransformStamped"](
        header=_header(stamp_ns, parent),
        child_frame_id=child,
        transform=g["geometry_msgs/msg/Transform"](
            translation=g["geometry_msgs/msg/Vector3"](x=t[0], y=t[1], z=t[2]),
            rotation=g["geometry_msgs/msg/Quaternion"](x=q[0], y=q[1], z=q[2], w=q[3]),
        ),
    )


def _info(t_ns, frame, k, d, model):
    return M["sensor_msgs/msg/CameraInfo"](
        header=_header(t_ns, frame),
        height=H,
        width=W,
        distortion_model=model,
        d=np.array(d, np.float64),
        k=np.array(k, np.float64),
        r=np.eye(3).ravel(),
        p=np.array(k[:3] + [0.0] + k[3:6] + [0.0] + k[6:] + [0.0], np.float64),
        binning_x=0,
        binning_y=0,
        roi=M["sensor_msgs/msg/RegionOfInterest"](
            x_offset=0, y_offset=0, height=0, width=0, do_rectify=False
        ),
    )


def _image(i: int) -> np.ndarray:
    rng = np.random.default_rng(i)
    img = cv2.resize(rng.integers(0, 256, (6, 8, 3), dtype=np.uint8), (W, H), interpolation=cv2.INTER_LINEAR)
    return img


def _cloud(i: int, t_ns: int):
    rng = np.random.default_rng(100 + i)
    n = 50
    dtype = np.dtype(
        [
            ("x", "<f4"),
            ("y", "<f4"),
            ("z", "<f4"),
            ("intensity", "<f4"),
            ("t", "<u4"),
            ("ring", "<u2"),
            ("pad", "<u2"),
        ]
    )
    arr = np.zeros(n, dtype)
    arr["x"], arr["y"], arr["z"] = rng.uniform(-20, 20, (3, n)).astype(np.float32)
    arr["x"][0] = np.nan  # a return that did not come back: dropped
    arr["intensity"] = rng.uniform(0, 255, n)
    arr["t"] = np.sort(rng.integers(0, 100_000_000, n))
    arr["ring"] = rng.integers(0, 16, n)
    arr["ring"][1] = 15
    pf = M["sensor_msgs/msg/PointField"]
    fields = [
        pf(name="x", offset=0, datatype=7, count=1),
        pf(name="y", offset=4, datatype=7, count=1),
        pf(name="z", offset=8, datatype=7, count=1),
        pf(name="intensity", offset=12, datatype=7, count=1),
        pf(name="t", offset=16, datatype=6, count=1),
        pf(name="ring", offset=20, datatype=4, count=1),
    ]
    msg = M["sensor_msgs/msg/PointCloud2"](
        header=_header(t_ns, "lidar_top"),
        height=1,
        width=n,
        fields=fields,
        is_bigendian=False,
        point_step=dtype.itemsize,
        row_step=dtype.itemsize * n,
        data=np.frombuffer(arr.tobytes(), np.uint8),
        is_dense=False,
    )
    return msg, arr


def write_bag(path, storage: StoragePlugin, *, bad_frame: bool = False) -> dict:
    """A 1 s bag: front camera raw rgb8 at 10 Hz with camera_info, side camera JPEG at 5 Hz with an equidistant
    camera_info, a 16-beam lidar at 5 Hz, /tf_static. Returns what was written, for the checks."""
    written = {"front": [], "side": [], "lidar": []}
    with Writer(path, version=9, storage_plugin=storage) as w:
        c_img = w.add_connection("/front/image_raw", "sensor_msgs/msg/Image", typestore=TS)
        c_info = w.add_connection("/front/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS)
        c_side = w.add_connection(
            "/side/image_raw/compressed", "sensor_msgs/msg/CompressedImage", typestore=TS
        )
        c_side_info = w.add_connection("/side/camera_info", "sensor_msgs/msg/CameraInfo", typestore=TS)
        c_pts = w.add_connection("/lidar/points", "sensor_msgs/msg/PointCloud2", typestore=TS)
        c_tf = w.add_connection("/tf_static", "tf2_msgs/msg/TFMessage", typestore=TS)
        c_odom = w.add_connection("/odom_note", "std_msgs/msg/String", typestore=TS)
        tfs = [
            _tf("base_link", "front_optical", FRONT_T, FRONT_Q, T0_NS),
            _tf("base_link", "lidar_top", LIDAR_T, LIDAR_Q, T0_NS),
            _tf("base_link", "side_mount", SIDE_MOUNT_T, SIDE_MOUNT_Q, T0_NS),
            _tf("side_mount", "side_optical", (0.0, 0.0, 0.05), SIDE_OPT_Q, T0_NS),
        ]
        msg = M["tf2_msgs/msg/TFMessage"](transforms=tfs)
        w.write(c_tf, T0_NS, TS.serialize_cdr(msg, "tf2_msgs/msg/TFMessage"))
        w.write(c_odom, T0_NS, TS.serialize_cdr(M["std_msgs/msg/String"](data="x"), "std_msgs/msg/String"))
        for i in range(10):
            t = T0_NS + i * 100_000_000
            log = t + 3_000_000  # logged 3 ms after capture: the header stamp is what counts
            img = _image(i)
            enc = "rgb8"
            data = img
            if bad_frame and i == 4:
                enc = "yuv_unknown"
            m = M["sensor_msgs/msg/Image"](
                header=_header(t, "front_optical"),
                height=H,
                width=W,
                encoding=enc,
                is_bigendian=0,
                step=W * 3,
                data=np.frombuffer(data.tobytes(), np.uint8),
            )
            w.write(c_img, log, TS.serialize_cdr(m, "sensor_msgs/msg/Image"))
            if enc == "rgb8":
                written["front"].append((t, img))
            w.write(
                c_info,
                log,
                TS.serialize_cdr(
                    _info(t, "front_optical", K_FRONT, D_FRONT, "plumb_bob"), "sensor_msgs/msg/CameraInfo"
                ),
            )
            if i % 2 == 0:
                ts = t + 20_000_000
                ok, jpg = cv2.imencode(".jpg", cv2.cvtColor(_image(50 + i), cv2.COLOR_RGB2BGR))
                cm = M["sensor_msgs/msg/CompressedImage"](
                    header=_header(ts, "side_optical"),
                    format="jpeg",
                    data=np.frombuffer(jpg.tobytes(), np.uint8),
                )
                w.write(c_side, ts + 1_000_000, TS.serialize_cdr(cm, "sensor_msgs/msg/CompressedImage"))
                written["side"].append((ts, jpg))
                w.write(
                    c_side_info,
                    ts,
                    TS.serialize_cdr(
                        _info(ts, "side_optical", K_SIDE, D_SIDE, "equidistant"), "sensor_msgs/msg/CameraInfo"
                    ),
                )
                tl = t + 50_000_000
                pm, arr = _cloud(i, tl)
                w.write(c_pts, tl + 5_000_000, TS.serialize_cdr(pm, "sensor_msgs/msg/PointCloud2"))
                written["lidar"].append((tl, arr))
    return written


def _pose(t, q) -> np.ndarray:
    m = np.eye(4)
    m[:3, :3] = Rotation.from_quat(q).as_matrix()
    m[:3, 3] = t
    return m


@pytest.fixture(scope="module", params=[StoragePlugin.SQLITE3, StoragePlugin.MCAP], ids=["db3", "mcap"])
def bag(request, tmp_path_factory):
    path = tmp_path_factory.mktemp("bags") / f"run_{request.param.name.lower()}"
    return path, write_bag(path, request.param)


def test_rig_from_camera_info_and_tf_static(bag):
    path, _ = bag
    with open_source(f"ros2:{path}") as src:
        rig = src.rig
        assert isinstance(src, Ros2BagSource) and src.root_frame == "base_link" and src.calibrated
    assert sorted(rig.cameras) == ["front_optical", "side_optical"] and list(rig.lidars) == ["lidar_top"]
    front, side = rig.camera("front_optical"), rig.camera("side_optical")
    np.testing.assert_allclose(front.K.ravel(), K_FRONT)
    np.testing.assert_allclose(front.dist, D_FRONT)
    assert front.model == "pinhole" and front.size == (W, H)
    np.testing.assert_allclose(side.K.ravel(), K_SIDE)
    assert side.model == "fisheye"
    np.testing.assert_allclose(side.dist, D_SIDE)
    # poses: rig (base_link) from sensor, chained through side_mount for the side camera
    np.testing.assert_allclose(front.world_from_camera, _pose(FRONT_T, FRONT_Q), atol=1e-12)
    np.testing.assert_allclose(rig.lidar("lidar_top").rig_from_lidar, _pose(LIDAR_T, LIDAR_Q), atol=1e-12)
    side_expected = _pose(SIDE_MOUNT_T, SIDE_MOUNT_Q) @ _pose((0, 0, 0.05), SIDE_OPT_Q)
    np.testing.assert_allclose(side.world_from_camera, side_expected, atol=1e-12)
    # the front camera looks along base_link's +x: its optical axis (camera z) in the rig is (1, 0, 0)
    np.testing.assert_allclose(front.world_from_camera[:3, 2], [1, 0, 0], atol=1e-12)
    assert rig.lidar("lidar_top").beams == 16
    # rates from the bag's message counts over its span
    assert 9.0 < rig.cameras["front_optical"].rate_hz < 11.5
    assert 4.0 < rig.lidars["lidar_top"].rate_hz < 6.5


def test_frames_scans_and_timestamps_match_what_was_written(bag):
    path, written = bag
    with open_source(f"ros2:{path}") as src:
        samples = list(src)
        report = src.report
    times = [s.capture_ns for s in samples]
    assert times == sorted(times)
    front = [s for s in samples if isinstance(s, Frame) and s.camera == "front_optical"]
    side = [s for s in samples if isinstance(s, Frame) and s.camera == "side_optical"]
    scans = [s for s in samples if isinstance(s, Scan)]
    assert [f.capture_ns for f in front] == [t for t, _ in written["front"]]
    for f, (_t, img) in zip(front, written["front"], strict=True):
        np.testing.assert_array_equal(f.image, img)  # raw rgb8: bit-exact
    assert [f.seq for f in front] == list(range(len(front)))
    assert [f.capture_ns for f in side] == [t for t, _ in written["side"]]
    for f, (_t, jpg) in zip(side, written["side"], strict=True):  # the oracle: OpenCV decoding the same bytes
        np.testing.assert_array_equal(
            f.image, cv2.cvtColor(cv2.imdecode(jpg, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        )
    assert [s.capture_ns for s in scans] == [t for t, _ in written["lidar"]]
    for s, (t, arr) in zip(scans, written["lidar"], strict=True):
        keep = np.isfinite(arr["x"])
        assert len(s) == keep.sum() == len(arr) - 1
        np.testing.assert_array_equal(s.points, np.stack([arr["x"], arr["y"], arr["z"]], 1)[keep])
        np.testing.assert_array_equal(s.intensity, arr["intensity"][keep])
        np.testing.assert_array_equal(s.beam, arr["ring"][keep].astype(np.int16))
        np.testing.assert_array_equal(s.time_ns, t + arr["t"][keep].astype(np.int64))
    # rosbags' own reader as the count oracle
    with AnyReader([path], default_typestore=TS) as reader:
        n = {c.topic: c.msgcount for c in reader.connections}
    assert report.delivered["/front/image_raw"] == n["/front/image_raw"] == 10
    assert report.delivered["/lidar/points"] == n["/lidar/points"] == 5
    assert "/odom_note" in report.ignored_topics and not report.dropped


def test_a_bad_frame_is_dropped_counted_and_the_rest_delivered(tmp_path):
    path = tmp_path / "bad"
    written = write_bag(path, StoragePlugin.SQLITE3, bad_frame=True)
    with Ros2BagSource(path) as src:
        frames = [s for s in src if isinstance(s, Frame) and s.camera == "front_optical"]
        assert src.report.dropped["/front/image_raw"] == 1
        assert "yuv_unknown" in src.report.summary()
    assert [f.capture_ns for f in frames] == [t for t, _ in written["front"]] and len(frames) == 9


def test_a_single_db3_file_opens_by_its_suffix(tmp_path):
    path = tmp_path / "one"
    write_bag(path, StoragePlugin.SQLITE3)
    (db3,) = path.glob("*.db3")
    with open_source(str(db3)) as src:
        assert sorted(src.rig.cameras) == ["front_optical", "side_optical"]
        assert sum(isinstance(s, Scan) for s in src) == 5


def test_bad_specs_name_the_bag(tmp_path):
    with pytest.raises(Ros2BagError, match="no such ROS 2 bag"):
        open_source(f"ros2:{tmp_path / 'missing'}")
    with pytest.raises(Ros2BagError, match="without metadata.yaml"):
        open_source(f"ros2:{tmp_path}")
    (tmp_path / "x.txt").write_text("hello")
    with pytest.raises(Ros2BagError, match="not a ROS 2 bag"):
        open_source(f"ros2:{tmp_path / 'x.txt'}")
    with pytest.raises(SourceSpecError, match="needs a bag"):
        open_source("ros2:")


def test_cli_info_and_record_a_bag(bag, tmp_path):
    path, written = bag
    run = [sys.executable, "-m", "teleview.cli.main"]
    proc = subprocess.run(
        [*run, "info", f"ros2:{path}", "-n", "3"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 0, proc.stderr
    assert "front_optical" in proc.stdout and "lidar_top" in proc.stdout
    out = tmp_path / "rec.mcap"
    proc = subprocess.run(
        [*run, "record", f"ros2:{path}", "--out", str(out), "--video", "png"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    with open_source(str(out)) as replay:
        frames = [s for s in replay if isinstance(s, Frame) and s.camera == "front_optical"]
        np.testing.assert_allclose(replay.rig.camera("front_optical").K.ravel(), K_FRONT)
    assert [f.capture_ns for f in frames] == [t for t, _ in written["front"]]
    np.testing.assert_array_equal(frames[3].image, written["front"][3][1])
    proc = subprocess.run(
        [*run, "info", f"ros2:{tmp_path / 'nope'}"], capture_output=True, text=True, timeout=120
    )
    assert proc.returncode == 2 and proc.stderr.count("\n") == 1 and "nope" in proc.stderr
