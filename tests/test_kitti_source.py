"""KITTI sources: the real object frames, and a raw drive built in tmp_path from synthetic images and scans with the
real timestamp files and the real calibration.

Oracles: ``cv2.imread`` (BGR, reversed here to RGB) and ``np.fromfile`` for the content; ``numpy.datetime64`` for
the nanosecond times; KITTI's own ``velodyne_points/timestamps.txt`` (the moment the laser faces forward) for the
per-point time model.
"""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from teleview.rig import RigError, kitti_object_rig
from teleview.sensors import Frame, Scan, SensorDataError, Source
from teleview.sensors.kitti import KittiObjectSource, KittiRawSource, read_kitti_timestamps, read_velodyne_bin


def _ns(line: str) -> int:
    return int(np.datetime64(line.strip().replace(" ", "T"), "ns").astype(np.int64))


def _stamps(path: Path) -> list[int]:
    return [_ns(line) for line in path.read_text().splitlines() if line.strip()]


# -- object ------------------------------------------------------------------------------------------------------
@pytest.mark.data
def test_object_source_yields_real_frames_and_scans(data_dir):
    root = data_dir / "kitti" / "object"
    src = KittiObjectSource(root)
    assert isinstance(src, Source)
    assert [s.name for s in src.streams()] == ["cam2", "velodyne"]
    samples = list(src)
    assert src.finished and src.read() is None
    assert [(type(s).__name__, s.sensor, s.seq) for s in samples] == [
        ("Scan", "velodyne", 0),
        ("Frame", "cam2", 0),
        ("Scan", "velodyne", 1),
        ("Frame", "cam2", 1),
    ]
    times = [s.capture_ns for s in samples]
    assert times == sorted(times) and times[-1] == 100_000_000
    for k, fid in enumerate(("000000", "000001")):
        frame = samples[2 * k + 1]
        assert isinstance(frame, Frame)
        np.testing.assert_array_equal(
            frame.image, cv2.imread(str(root / "image_2" / f"{fid}.png"))[..., ::-1]
        )
        scan = samples[2 * k]
        raw = np.fromfile(root / "velodyne" / f"{fid}.bin", dtype=np.float32).reshape(-1, 4)
        assert isinstance(scan, Scan) and scan.points.dtype == np.float32
        np.testing.assert_array_equal(scan.points, raw[:, :3])
        np.testing.assert_array_equal(scan.intensity, raw[:, 3])
        # each frame's rig has that frame's image size and calibration, and the frame carries it
        rig = src.rig_at(k)
        assert frame.rig is rig and rig.camera("cam2").size == (frame.width, frame.height)
        expected = kitti_object_rig(root / "calib" / f"{fid}.txt")
        np.testing.assert_array_equal(
            rig.lidar("velodyne").rig_from_lidar, expected.lidar("velodyne").rig_from_lidar
        )
    p2 = next(
        line for line in (root / "calib" / "000001.txt").read_text().splitlines() if line.startswith("P2:")
    )
    np.testing.assert_array_equal(src.calib_at(1).P[2], np.array(p2.split()[1:], dtype=float).reshape(3, 4))
    # the rig holds what the source delivers: the folder has image_2 only, though the calib describes four cameras
    assert src.rig is src.rig_at(0)
    assert list(src.rig.cameras) == ["cam2"] and list(src.rig.lidars) == ["velodyne"]


def _object_root(tmp_path: Path, n: int = 2, size=(64, 20)) -> Path:
    root = tmp_path / "object"
    for d in ("calib", "image_2", "image_3", "velodyne"):
        (root / d).mkdir(parents=True)
    p = "7.0e+02 0 3.2e+01 {} 0 7.0e+02 1.0e+01 0 0 0 1 0"
    calib = "".join(f"P{i}: {p.format(-386.0 * (i % 2))}\n" for i in range(4))
    calib += "R0_rect: 1 0 0 0 1 0 0 0 1\nTr_velo_to_cam: 0 -1 0 0 0 0 -1 0 1 0 0 0\n"
    rng = np.random.default_rng(7)
    for k in range(n):
        fid = f"{k:06d}"
        (root / "calib" / f"{fid}.txt").write_text(calib)
        for cam in ("image_2", "image_3"):
            cv2.imwrite(
                str(root / cam / f"{fid}.png"), rng.integers(0, 256, (size[1], size[0], 3), dtype=np.uint8)
            )
        rng.normal(size=(100, 4)).astype(np.float32).tofile(root / "velodyne" / f"{fid}.bin")
    return root


def test_object_source_synthetic_order_and_cameras(tmp_path):
    root = _object_root(tmp_path, n=3)
    src = KittiObjectSource(root)
    assert src.camera_names == ["cam2", "cam3"] and len(src) == 9
    order = [(s.capture_ns, s.sensor) for s in src]
    assert order == [(k * 100_000_000, n) for k in range(3) for n in ("velodyne", "cam2", "cam3")]
    img = cv2.imread(str(root / "image_3" / "000002.png"))[..., ::-1]
    last = [s for s in KittiObjectSource(root, cameras=("cam3",), lidar=False)][-1]
    np.testing.assert_array_equal(last.image, img)
    assert src.rig.camera("cam2").size == (64, 20)
    assert list(src.rig.cameras) == ["cam2", "cam3"] and list(src.rig.lidars) == ["velodyne"]
    images_only = KittiObjectSource(root, cameras=("cam3",), lidar=False)
    assert list(images_only.rig.cameras) == ["cam3"] and images_only.rig.lidars == {}
    assert all(f.rig is images_only.rig_at(f.seq) for f in images_only)


def test_frame_rig_must_describe_the_frame(tmp_path):
    root = _object_root(tmp_path, n=1)
    rig = KittiObjectSource(root).rig
    image = np.zeros((20, 64, 3), np.uint8)
    assert Frame(image, "cam2", 0, 0, rig=rig).rig is rig
    assert Frame(image, "cam2", 0, 0).rig is None
    with pytest.raises(SensorDataError, match=r"image is 63x20, its rig 'kitti-object-000000' says 64x20"):
        Frame(image[:, :63], "cam2", 0, 0, rig=rig)
    with pytest.raises(SensorDataError, match=r"its rig 'kitti-object-000000' has no camera 'cam0'"):
        Frame(image, "cam0", 0, 0, rig=rig)
    with pytest.raises(SensorDataError, match=r"rig must be a teleview.rig.Rig or None, got str"):
        Frame(image, "cam2", 0, 0, rig="rig.toml")


def test_object_frame_whose_cameras_differ_in_size_is_refused(tmp_path):
    root = _object_root(tmp_path, n=1)
    cv2.imwrite(str(root / "image_3" / "000000.png"), np.zeros((21, 64, 3), np.uint8))
    with pytest.raises(SensorDataError, match=r"image_3/000000\.png: 64x21 pixels, but frame 000000's first"):
        list(KittiObjectSource(root))


def test_object_source_bad_input(tmp_path):
    root = _object_root(tmp_path)
    (root / "velodyne" / "000001.bin").unlink()
    with pytest.raises(
        SensorDataError, match=r"velodyne/000001\.bin: missing \(calib/000001\.txt has no scan\)"
    ):
        KittiObjectSource(root)
    (root / "velodyne" / "000001.bin").write_bytes(b"\0" * 18)
    src = KittiObjectSource(root)
    with pytest.raises(
        SensorDataError,
        match=r"000001\.bin: 16 bytes is not a whole number of points|000001\.bin: .*16 bytes per point",
    ):
        list(src)
    (root / "velodyne" / "000001.bin").write_bytes(b"\0" * 32)
    (root / "image_2" / "000000.png").write_bytes(b"not a png")
    with pytest.raises(SensorDataError, match=r"image_2/000000\.png: cannot read image"):
        list(KittiObjectSource(root))
    with pytest.raises(SensorDataError, match=r"image_1: folder not found \(camera cam1 asked for\)"):
        KittiObjectSource(root, cameras=("cam1",))
    with pytest.raises(RigError, match=r"nowhere/calib: folder not found"):
        KittiObjectSource(tmp_path / "nowhere")


def test_velodyne_bin_reader(tmp_path):
    pts = np.arange(40, dtype=np.float32).reshape(10, 4)
    pts.tofile(tmp_path / "s.bin")
    xyz, refl = read_velodyne_bin(tmp_path / "s.bin")
    np.testing.assert_array_equal(xyz, pts[:, :3])
    np.testing.assert_array_equal(refl, pts[:, 3])


# -- raw ---------------------------------------------------------------------------------------------------------
N_RAW = 4


def _raw_drive(data_dir: Path, tmp_path: Path, size=(1242, 375), n=N_RAW) -> Path:
    """A raw drive folder: synthetic images and scans, the real drive-0001 timestamp files."""
    real = data_dir / "kitti" / "raw_2011_09_26_drive_0001_timestamps"
    drive = tmp_path / "2011_09_26_drive_0001_sync"
    yy, xx = np.mgrid[0 : size[1], 0 : size[0]]
    for i in range(4):
        d = drive / f"image_{i:02d}"
        (d / "data").mkdir(parents=True)
        shutil.copy(real / f"image_{i:02d}" / "timestamps.txt", d / "timestamps.txt")
        for k in range(n):
            if i < 2:  # KITTI's cameras 0 and 1 are grey
                img = ((xx + yy + 40 * k) % 256).astype(np.uint8)
            else:
                img = np.dstack([(xx + k) % 256, (yy * 2) % 256, np.full_like(xx, 60 * i)]).astype(np.uint8)
            cv2.imwrite(str(d / "data" / f"{k:010d}.png"), img)
    v = drive / "velodyne_points"
    (v / "data").mkdir(parents=True)
    for name in ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt"):
        shutil.copy(real / "velodyne_points" / name, v / name)
    for k in range(n):
        # four points: ahead, left, right, just right of behind (azimuth 0, +90, -90, -180 degrees)
        pts = np.array([[10, 0, 0, 0.1], [0, 10, 0, 0.2], [0, -10, 0, 0.3], [-10, -1e-6, 0, 0.4]], np.float32)
        pts[:, 2] = k
        pts.tofile(v / "data" / f"{k:010d}.bin")
    return drive


@pytest.mark.data
def test_raw_source_order_times_and_content(data_dir, tmp_path):
    drive = _raw_drive(data_dir, tmp_path)
    real = data_dir / "kitti" / "raw_2011_09_26_drive_0001_timestamps"
    src = KittiRawSource(drive, data_dir / "kitti" / "raw_2011_09_26_calib")
    assert (
        src.rectified
        and src.rig.camera("cam2").size == (1242, 375)
        and not src.rig.camera("cam2").has_distortion
    )
    assert [s.name for s in src.streams()] == ["cam0", "cam1", "cam2", "cam3", "velodyne"]
    assert list(src.rig.cameras) == ["cam0", "cam1", "cam2", "cam3"] and list(src.rig.lidars) == ["velodyne"]
    samples = list(src)
    assert len(samples) == 5 * N_RAW

    # expected order: every (time, sensor) from the real timestamp files, sorted by the test itself
    expected = []
    for i in range(4):
        expected += [(t, f"cam{i}") for t in _stamps(real / f"image_{i:02d}" / "timestamps.txt")[:N_RAW]]
    expected += [(t, "velodyne") for t in _stamps(real / "velodyne_points" / "timestamps_start.txt")[:N_RAW]]
    assert [(s.capture_ns, s.sensor) for s in samples] == sorted(expected)
    assert samples[0].capture_ns == _ns("2011-09-26 13:02:25.899635528")  # first sweep start, to the ns

    frames = [s for s in samples if isinstance(s, Frame)]
    cam0 = next(f for f in frames if f.camera == "cam0" and f.seq == 1)
    grey = cv2.imread(str(drive / "image_00" / "data" / "0000000001.png"), cv2.IMREAD_GRAYSCALE)
    for c in range(3):
        np.testing.assert_array_equal(cam0.image[..., c], grey)
    cam2 = next(f for f in frames if f.camera == "cam2" and f.seq == 3)
    np.testing.assert_array_equal(
        cam2.image, cv2.imread(str(drive / "image_02" / "data" / "0000000003.png"))[..., ::-1]
    )
    # we wrote planes in OpenCV's BGR order, so the third (60 * camera index) is red: channel 0 of RGB
    assert cam2.image[0, 0, 0] == 120 and cam2.image[0, 0, 2] == 3

    scans = [s for s in samples if isinstance(s, Scan)]
    trigger = _stamps(real / "velodyne_points" / "timestamps.txt")
    start = _stamps(real / "velodyne_points" / "timestamps_start.txt")
    end = _stamps(real / "velodyne_points" / "timestamps_end.txt")
    for k, scan in enumerate(scans):
        assert scan.seq == k and scan.capture_ns == start[k]
        np.testing.assert_array_equal(scan.intensity, np.float32([0.1, 0.2, 0.3, 0.4]))
        # the forward point is measured when the laser faces forward: KITTI's trigger time, within 10 us
        assert abs(int(scan.time_ns[0]) - trigger[k]) < 10_000
        # left is a quarter turn after the start (clockwise from behind), right three quarters, just right of
        # behind is the last point of the sweep
        span = end[k] - start[k]
        assert abs(int(scan.time_ns[1]) - (start[k] + span // 4)) < 10
        assert abs(int(scan.time_ns[2]) - (start[k] + 3 * span // 4)) < 10
        assert abs(int(scan.time_ns[3]) - end[k]) < 10
    # the rates the source reports come from the timestamps: about 10 Hz
    for info in src.streams():
        assert info.rate_hz == pytest.approx(9.7, abs=0.3)


@pytest.mark.data
def test_raw_source_unrectified_images_pick_unrectified_rig(data_dir, tmp_path):
    drive = _raw_drive(data_dir, tmp_path, size=(1392, 512), n=1)
    src = KittiRawSource(drive, data_dir / "kitti" / "raw_2011_09_26_calib")
    assert not src.rectified
    cam = src.rig.camera("cam2")
    assert cam.size == (1392, 512) and cam.has_distortion
    assert next(iter(src)).capture_ns == _ns("2011-09-26 13:02:25.899635528")


@pytest.mark.data
def test_raw_source_bad_input(data_dir, tmp_path):
    calib = data_dir / "kitti" / "raw_2011_09_26_calib"
    drive = _raw_drive(data_dir, tmp_path, n=2)
    stamps = drive / "image_02" / "timestamps.txt"
    lines = stamps.read_text().splitlines()
    stamps.write_text("\n".join([lines[0], "2011-09-26 13:02:26,064785152"]) + "\n")
    with pytest.raises(
        SensorDataError, match=r"image_02/timestamps\.txt:2: expected 'YYYY-MM-DD HH:MM:SS"
    ):
        KittiRawSource(drive, calib)
    stamps.write_text(lines[0] + "\n")
    with pytest.raises(SensorDataError, match=r"image_02/timestamps\.txt: 1 timestamps for 2 files"):
        KittiRawSource(drive, calib)
    stamps.write_text("2011-02-30 13:02:26.1\n2011-09-26 13:02:26.2\n")
    with pytest.raises(SensorDataError, match=r"timestamps\.txt:1: not a valid date and time"):
        KittiRawSource(drive, calib)
    stamps.write_text("\n".join(lines) + "\n")
    (drive / "velodyne_points" / "data" / "0000000001.bin").write_bytes(b"\0" * 20)
    with pytest.raises(SensorDataError, match=r"0000000001\.bin: 20 bytes is not a whole number of points"):
        list(KittiRawSource(drive, calib))
    with pytest.raises(RigError, match=r"no_calib: folder not found"):
        KittiRawSource(drive, tmp_path / "no_calib")
    with pytest.raises(SensorDataError, match=r"drive_x: folder not found"):
        KittiRawSource(tmp_path / "drive_x", calib)


def test_timestamps_to_integer_ns(tmp_path):
    path = tmp_path / "timestamps.txt"
    path.write_text("2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.5\n\n")
    got = read_kitti_timestamps(path)
    assert got.dtype == np.int64
    assert got.tolist() == [_ns("2011-09-26 13:02:25.964389445"), _ns("2011-09-26 13:02:26.500000000")]
    path.write_text("")
    with pytest.raises(SensorDataError, match=r"timestamps\.txt: empty timestamp file"):
        read_kitti_timestamps(path)
