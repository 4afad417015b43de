"""KITTI object frames and a KITTI raw drive through `teleview render` and the console's pipeline: every view
(augmented, novel_behind, novel_between, depth) of every frame, each frame at its own size and with its own
calibration (frame 000000 is 1224x370, frame 000001 is 1242x375), and 0 frames rendered as an error.

Oracles: the PNG sizes of the real images; KITTI's own equation ``x = P2 R0_rect Tr_velo_to_cam X``, with the
matrices read here from the frame's calib file, for where each lidar point lands and how deep it is (the completed
depth must agree there); a rig without an occluder shows camera A as it is (the augmented view equals the frame).
"""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest
from typer.testing import CliRunner

from teleview.cli.main import app
from teleview.sensors import Frame, Scan

VIEWS = ("augmented", "novel_behind", "novel_between", "depth")
SIZES = {"000000": (1224, 370), "000001": (1242, 375)}  # (width, height), the PNGs' own


@pytest.fixture(scope="module")
def object_root(data_dir) -> Path:
    return data_dir / "kitti" / "object"


def _cli(*args: str):
    return CliRunner().invoke(app, list(args), catch_exceptions=False)


def _calib(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for line in path.read_text().splitlines():
        if ":" in line:
            key, values = line.split(":", 1)
            out[key.strip()] = np.array(values.split(), float)
    return out


def _lidar_depth_agreement(
    depth_m: np.ndarray, calib_file: Path, scan_file: Path, size
) -> tuple[float, float]:
    """(median relative error, share within 5 %) of ``depth_m`` (at any fraction of ``size``) at the pixels where
    KITTI's own equation puts the scan's points, against their depth along the camera axis."""
    cal = _calib(calib_file)
    p2 = cal["P2"].reshape(3, 4)
    r0 = np.eye(4)
    r0[:3, :3] = cal["R0_rect"].reshape(3, 3)
    tr = np.eye(4)
    tr[:3] = cal["Tr_velo_to_cam"].reshape(3, 4)
    pts = np.fromfile(scan_file, np.float32).reshape(-1, 4)[:, :3].astype(np.float64)
    x = np.c_[pts, np.ones(len(pts))] @ (p2 @ r0 @ tr).T
    z = x[:, 2]
    keep = z > 1.0
    u, v, z = x[keep, 0] / z[keep], x[keep, 1] / z[keep], z[keep]
    h, w = depth_m.shape
    uu = np.rint((u + 0.5) * w / size[0] - 0.5).astype(int)
    vv = np.rint((v + 0.5) * h / size[1] - 0.5).astype(int)
    inside = (uu >= 0) & (uu < w) & (vv >= 0) & (vv < h)
    assert inside.sum() > 5000
    rel = np.abs(depth_m[vv[inside], uu[inside]] - z[inside]) / z[inside]
    return float(np.median(rel)), float(np.mean(rel < 0.05))


def _raw_drive(data_dir: Path, tmp_path: Path, n: int = 2) -> Path:
    """A KITTI raw drive: object frame 000001's image and scan (1242x375, recorded on 2011-09-26, the day of the
    raw calibration) as frames 0..n-1, with drive 0001's real timestamp files."""
    real = data_dir / "kitti" / "raw_2011_09_26_drive_0001_timestamps"
    obj = data_dir / "kitti" / "object"
    drive = tmp_path / "2011_09_26_drive_0001_sync"
    cam = drive / "image_02"
    (cam / "data").mkdir(parents=True)
    shutil.copy(real / "image_02" / "timestamps.txt", cam / "timestamps.txt")
    velo = drive / "velodyne_points"
    (velo / "data").mkdir(parents=True)
    for name in ("timestamps.txt", "timestamps_start.txt", "timestamps_end.txt"):
        shutil.copy(real / "velodyne_points" / name, velo / name)
    for k in range(n):
        shutil.copy(obj / "image_2" / "000001.png", cam / "data" / f"{k:010d}.png")
        shutil.copy(obj / "velodyne" / "000001.bin", velo / "data" / f"{k:010d}.bin")
    return drive


def _raw_calib(data_dir: Path) -> Path:
    return data_dir / "kitti" / "raw_2011_09_26_calib"


# -- render --------------------------------------------------------------------------------------------------------
@pytest.mark.data
def test_render_kitti_object_every_view_at_each_frames_size_and_calibration(object_root, tmp_path):
    out = tmp_path / "render"
    res = _cli("render", f"kitti:{object_root}", "--out", str(out), "-n", "5")
    assert res.exit_code == 0, res.output
    timing = json.loads((out / "timing.json").read_text())
    assert timing["frames"] == 2 and timing["flags"] == {}, timing
    for k, fid in enumerate(("000000", "000001")):
        w, h = SIZES[fid]
        stem = f"{k:05d}"
        augmented = cv2.imread(str(out / f"augmented_{stem}.png"))
        assert augmented.shape == (h, w, 3), (fid, augmented.shape)
        # no occluder on the KITTI car: the augmented view is the camera's frame as it is
        np.testing.assert_array_equal(augmented, cv2.imread(str(object_root / "image_2" / f"{fid}.png")))
        for view in ("novel_behind", "novel_between", "depth"):
            img = cv2.imread(str(out / f"{view}_{stem}.png"))
            assert img.shape == (round(h / 2), round(w / 2), 3), (fid, view, img.shape)
        novel = cv2.imread(str(out / f"novel_between_{stem}.png"))
        assert (novel.max(axis=2) > 0).mean() > 0.5  # splatted from the one camera, not an empty image
        depth_m = cv2.imread(str(out / f"depth_mm_{stem}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        assert (depth_m > 0).mean() > 0.9
        # the depth is this frame's lidar seen through this frame's calibration
        median, within = _lidar_depth_agreement(
            depth_m, object_root / "calib" / f"{fid}.txt", object_root / "velodyne" / f"{fid}.bin", (w, h)
        )
        assert median < 0.01 and within > 0.8, (fid, median, within)


@pytest.mark.data
@pytest.mark.parametrize("completion", ["guided", "rings"])
def test_render_kitti_raw_drive(data_dir, tmp_path, completion):
    drive = _raw_drive(data_dir, tmp_path)
    out = tmp_path / "render"
    spec = f"kitti:{drive},calib={_raw_calib(data_dir)}"
    res = _cli("render", spec, "--out", str(out), "-n", "5", "--completion", completion)
    assert res.exit_code == 0, res.output
    timing = json.loads((out / "timing.json").read_text())
    assert timing["frames"] == 2 and timing["completion"] == completion, timing
    for stem in ("00000", "00001"):
        assert cv2.imread(str(out / f"augmented_{stem}.png")).shape == (375, 1242, 3)
        for view in ("novel_behind", "novel_between", "depth"):
            assert cv2.imread(str(out / f"{view}_{stem}.png")).shape == (188, 621, 3), view
        depth_m = cv2.imread(str(out / f"depth_mm_{stem}.png"), cv2.IMREAD_UNCHANGED) / 1000.0
        assert (depth_m > 0).mean() > 0.9


@pytest.mark.data
def test_render_of_zero_frames_exits_2_naming_the_source(data_dir, tmp_path):
    # a raw drive whose camera folder has its timestamps but no image yet: the scans come, no frame does
    drive = _raw_drive(data_dir, tmp_path)
    for png in (drive / "image_02" / "data").glob("*.png"):
        png.unlink()
    spec = f"kitti:{drive},calib={_raw_calib(data_dir)}"
    res = _cli("render", spec, "--out", str(tmp_path / "render"), "-n", "2")
    assert res.exit_code == 2, res.output
    assert f"{spec}: rendered 0 frames" in res.output and "camera cam2" in res.output
    assert "teleview info" in res.output


def test_render_with_an_unknown_completion_is_one_line_naming_the_methods(tmp_path):
    res = _cli("render", "sim:width=64,height=36", "--out", str(tmp_path / "r"), "--completion", "magic")
    assert res.exit_code == 2, res.output
    assert "--completion must be one of guided, ipbasic, rings, got 'magic'" in res.output
    assert not (tmp_path / "r").exists()


def test_render_of_a_source_that_ends_at_once_exits_2(tmp_path):
    spec = "sim:width=64,height=36,columns=64,beams=8,duration=0"
    res = _cli("render", spec, "--out", str(tmp_path / "render"), "-n", "2")
    assert res.exit_code == 2, res.output
    assert f"{spec}: rendered 0 frames" in res.output


def test_eval_views_without_kitti_frames_under_data_exits_2(tmp_path):
    res = _cli("eval", "views", "--data", str(tmp_path), "--out", str(tmp_path / "eval.json"), "--quick")
    assert res.exit_code == 2, res.output
    assert f"--data {tmp_path}: no KITTI object frames" in res.output
    assert not (tmp_path / "eval.json").exists()


# -- console -------------------------------------------------------------------------------------------------------
def _feed(producer, source):
    """The console engine's order: the newest scan and each camera's newest frame, once per frame."""
    latest: dict[str, Frame] = {}
    scan = None
    for sample in source:
        if isinstance(sample, Scan):
            scan = sample
            continue
        latest[sample.camera] = sample
        images, stage_ms = producer.process(dict(latest), scan)
        yield sample, images, stage_ms


@pytest.mark.data
def test_console_producer_on_kitti_object_frames_follows_each_frames_rig(object_root):
    from teleview.console.producers import make_producer
    from teleview.console.view_producer import ViewPipelineProducer
    from teleview.sensors.kitti import KittiObjectSource

    src = KittiObjectSource(object_root)
    assert list(src.rig.cameras) == ["cam2"]  # the rig holds the one camera the folder has
    producer = make_producer(src.rig)
    assert isinstance(producer, ViewPipelineProducer)  # one camera and a lidar: the full pipeline
    seen = []
    for frame, images, stage_ms in _feed(producer, src):
        fid = src.frame_ids[frame.seq]
        w, h = SIZES[fid]
        assert frame.rig is src.rig_at(frame.seq) and producer.pipeline.rig is frame.rig
        assert set(images) == set(VIEWS), (fid, sorted(images))
        np.testing.assert_array_equal(images["augmented"], frame.image)
        assert producer.streams["augmented"] == (w, h)
        for view in VIEWS[1:]:
            assert images[view].shape == (round(h / 2), round(w / 2), 3), (fid, view)
            assert producer.streams[view] == (round(w / 2), round(h / 2)), (fid, view)
        assert producer.last_flags == [], producer.last_flags
        assert stage_ms["total_ms"] > 0
        seen.append(fid)
    assert seen == ["000000", "000001"]


@pytest.mark.data
def test_console_headless_kitti_object_writes_every_view(object_root, tmp_path):
    from teleview.console.run import run_headless
    from teleview.sensors.kitti import KittiObjectSource

    snap = run_headless(KittiObjectSource(object_root), tmp_path, frames=2)
    assert snap["error"] is None and snap["images_written"]["cam2"] == 2, snap
    w, h = SIZES["000000"]
    first = {view: cv2.imread(str(tmp_path / view / "00001.png")) for view in VIEWS}
    assert first["augmented"].shape == (h, w, 3)
    np.testing.assert_array_equal(first["augmented"], cv2.imread(str(object_root / "image_2" / "000000.png")))
    for view in VIEWS[1:]:
        fh, fw = first[view].shape[:2]  # half size; the console's H.264 encoders take even sizes
        assert abs(fh - h / 2) <= 1 and abs(fw - w / 2) <= 1, (view, first[view].shape)
    assert all(snap["encoded_bytes"].get(view, 0) > 0 for view in VIEWS), snap["encoded_bytes"]


@pytest.mark.data
def test_console_headless_kitti_object_writes_each_frame_at_its_own_size(object_root, tmp_path):
    from teleview.console.run import run_headless
    from teleview.sensors.kitti import KittiObjectSource

    run_headless(KittiObjectSource(object_root), tmp_path, frames=2)
    for k, fid in enumerate(("000000", "000001"), 1):
        w, h = SIZES[fid]
        assert cv2.imread(str(tmp_path / "cam2" / f"{k:05d}.png")).shape == (h, w, 3)
        assert cv2.imread(str(tmp_path / "augmented" / f"{k:05d}.png")).shape == (h, w, 3)
        for view in VIEWS[1:]:
            assert cv2.imread(str(tmp_path / view / f"{k:05d}.png")).shape == (round(h / 2), round(w / 2), 3)


@pytest.mark.data
def test_console_headless_kitti_raw_drive_writes_every_view(data_dir, tmp_path):
    from teleview.console.run import run_headless
    from teleview.sensors.kitti import KittiRawSource

    src = KittiRawSource(_raw_drive(data_dir, tmp_path, n=3), _raw_calib(data_dir))
    assert list(src.rig.cameras) == ["cam2"] and list(src.rig.lidars) == ["velodyne"]
    out = tmp_path / "console"
    snap = run_headless(src, out, frames=3)
    assert snap["error"] is None and snap["images_written"]["cam2"] == 3, snap
    for view in VIEWS:
        assert snap["images_written"].get(view, 0) >= 2, (view, snap["images_written"])
    frame = cv2.imread(str(data_dir / "kitti" / "object" / "image_2" / "000001.png"))
    for k in (1, 2):
        aug = cv2.imread(str(out / "augmented" / f"{k:05d}.png"))
        # 1242x375: the console's encoders take even sizes, so the odd last row is left out
        np.testing.assert_array_equal(aug, frame[: aug.shape[0]])
        assert aug.shape[1] == 1242 and aug.shape[0] in (374, 375)
        for view in VIEWS[1:]:
            vh, vw = cv2.imread(str(out / view / f"{k:05d}.png")).shape[:2]
            assert abs(vh - 375 / 2) <= 1 and abs(vw - 1242 / 2) <= 1, (view, vh, vw)
    depth = cv2.imread(str(out / "depth" / "00002.png"))
    assert (depth.max(axis=2) > 0).mean() > 0.9  # colourised depth, black where unknown
