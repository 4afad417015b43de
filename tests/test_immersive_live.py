"""The immersive mode on a live rig (`teleview immersive --source`): the stereo pair chosen from the rig, the AR
placed from the live lidar depth, and, in Chromium, the A1 ring where the target's 3D point projects in each eye and
the A3 label whole inside each eye's view.

Oracles: OpenCV's projectPoints of the target's 3D point through each camera's calibration (where each eye's anchor
pixel must be); a brute-force search over the scan's points for the nearest obstacle in the machine's path; for the
page, the target's point projected through a pinhole with the page's display field of view, which must itself be the
narrowest that fits the whole camera image in the eye (computed here from the image's half-angles)."""

from __future__ import annotations

import math
import time

import cv2
import numpy as np
import pytest

from teleview.geometry import CameraModel, as_transform
from teleview.immersive.live import (
    FLOOR_CLEARANCE_M,
    PATH_HALF_WIDTH_M,
    LiveStereo,
    StereoPairError,
    StereoPairSource,
    nearest_target,
    obstacle_points,
    stereo_pair,
)
from teleview.rig import CameraSpec, LidarSpec, Rig
from teleview.sensors import Frame, Scan, Source

W, H, F = 320, 180, 200.0
#: rig frame x forward, y left, z up; camera x right = -rig y, y down = -rig z, z forward = rig x
R_RIG_FROM_CAM = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def _camera(name: str, y_m: float, size=(W, H)) -> CameraModel:
    k = np.array([[F, 0, (size[0] - 1) / 2], [0, F, (size[1] - 1) / 2], [0, 0, 1]])
    return CameraModel(name, size[0], size[1], k, np.zeros(5), as_transform(R_RIG_FROM_CAM, [0.0, y_m, 1.5]))


def _rig(extra: dict | None = None) -> Rig:
    cams = {"left": _camera("left", 0.1), "right": _camera("right", -0.1), **(extra or {})}
    return Rig(
        "two_eyes",
        {n: CameraSpec(c, 20.0) for n, c in cams.items()},
        {"lidar": LidarSpec("lidar", as_transform(np.eye(3), [0.0, 0.0, 1.0]), 10.0)},
    )


#: the obstacle: a patch of a wall facing the machine, 2 m ahead and 1.3 m to its right, near the right image edge
WALL_X_M, WALL_Y_M, WALL_Z_M = 2.0, -1.3, 1.5


def _scan_points_in_lidar() -> np.ndarray:
    """Floor points (z = 0 in the rig) everywhere ahead, the wall patch, and a far wall outside the path."""
    gx, gy = np.meshgrid(np.linspace(0.5, 20, 60), np.linspace(-6, 6, 40))
    floor = np.column_stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)])
    wy, wz = np.meshgrid(np.linspace(-0.1, 0.1, 5), np.linspace(-0.1, 0.1, 5))
    wall = np.column_stack([np.full(wy.size, WALL_X_M), WALL_Y_M + wy.ravel(), WALL_Z_M + wz.ravel()])
    side = np.column_stack([np.full(10, 1.0), np.full(10, 3.0), np.linspace(0.5, 2.0, 10)])  # beside the path
    rig_pts = np.vstack([floor, wall, side])
    return (rig_pts - [0.0, 0.0, 1.0]).astype(np.float32)  # the lidar sits 1 m above the rig origin


def _image(seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    small = rng.integers(30, 140, (H // 10, W // 10, 3), dtype=np.uint8)  # darker than the A3 text
    img = cv2.resize(small, (W, H), interpolation=cv2.INTER_NEAREST)
    img[..., 0] = img[..., 0] // 2  # no magenta (the A1 ring's colour) in the scene
    return img


class _Rig(Source):
    """Two cameras at ``rate_hz`` and the lidar at 10 Hz, paced to the wall clock (capture times: wall clock)."""

    def __init__(self, rig: Rig, rate_hz: float = 20.0, paced: bool = True):
        self.rig = rig
        self.period_ns = int(1e9 / rate_hz)
        self.paced = paced
        self.images = {"left": _image(1), "right": _image(2)}
        self.points = _scan_points_in_lidar()
        self._queue: list = []
        self._k = 0
        self._t0 = time.time_ns()

    def read(self, timeout_s=None):
        if not self._queue:
            t = self._t0 + self._k * self.period_ns
            if self.paced:
                wait = (t - time.time_ns()) / 1e9
                if wait > 0:
                    time.sleep(wait)
            if self._k % 2 == 0:
                self._queue.append(Scan(self.points, "lidar", t, self._k // 2))
            self._queue += [Frame(self.images[c], c, t, self._k) for c in ("left", "right")]
            self._k += 1
        return self._queue.pop(0)


def test_stereo_pair_from_the_rig_and_refusals(data_dir):
    rig = _rig()
    assert stereo_pair(rig) == ("left", "right")
    assert stereo_pair(rig, ("right", "left")) == ("left", "right")  # either order: the left one is found
    with pytest.raises(StereoPairError, match="no camera"):
        stereo_pair(rig, ("left", "nope"))
    one = Rig("mono", {"left": CameraSpec(_camera("left", 0.0))})
    with pytest.raises(StereoPairError, match="no stereo pair"):
        stereo_pair(one)
    odd = _rig({"small": _camera("small", -0.5, (160, 90))})
    with pytest.raises(StereoPairError, match="same image size"):
        stereo_pair(odd, ("left", "small"))
    # a camera looking sideways is no partner
    turned = CameraModel(
        "turned", W, H, _camera("x", 0).K, np.zeros(5), as_transform(np.eye(3), [0, -0.1, 1.5])
    )
    with pytest.raises(StereoPairError):
        stereo_pair(_rig({"turned": turned}), ("left", "turned"))
    # KITTI's raw rig: four cameras side by side; the colour pair cam2 (left) / cam3 (right) is the default
    from teleview.sensors.kitti import kitti_raw_rig, read_kitti_raw_calib

    kitti = kitti_raw_rig(read_kitti_raw_calib(data_dir / "kitti" / "raw_2011_09_26_calib"), rectified=True)
    assert stereo_pair(kitti) == ("cam2", "cam3")
    assert stereo_pair(kitti, ("cam1", "cam0")) == ("cam0", "cam1")


def test_the_target_is_the_nearest_obstacle_in_the_path_and_its_anchors_reproject():
    rig = _rig()
    source = _Rig(rig, paced=False)
    live = LiveStereo(rig, "left", "right", "test")
    pairs = StereoPairSource(source, live)
    try:
        # brute force over the scan in the rig frame: clear of the floor, in the path, seen by both cameras
        pts = source.points.astype(np.float64) + [0.0, 0.0, 1.0]
        obst = obstacle_points(rig, Scan(source.points, "lidar", 0, 0))
        assert len(obst) == 25 + 10  # the wall patch and the side wall, not the floor
        assert np.all(obst[:, 2] > FLOOR_CLEARANCE_M)
        vp = live.viewpoints["rig"]
        cand = [
            p
            for p in pts
            if p[2] > FLOOR_CLEARANCE_M
            and abs(p[1]) <= PATH_HALF_WIDTH_M
            and all(
                c.in_image(c.project(p[None])[0])[0] and c.project(p[None])[1][0] > 0.5
                for c in (vp.left, vp.right)
            )
        ]
        dist = np.linalg.norm(np.array(cand) - vp.left.centre_in_world, axis=1)
        target = nearest_target(vp, obst)
        assert target is not None
        assert np.linalg.norm(target - vp.left.centre_in_world) == pytest.approx(dist.min(), abs=0.02)
        assert abs(target[1]) <= PATH_HALF_WIDTH_M  # the side wall, nearer but beside the path, is not it

        frame = None
        while live.scans == 0 or frame is None:
            frame = pairs.read()
        time.sleep(0.3)  # the depth thread
        frame = pairs.read()
        frame = pairs.read()
        assert frame.camera == "stereo" and frame.image.shape == (H, 2 * W, 3)
        np.testing.assert_array_equal(frame.image[:, :W], source.images["left"])
        np.testing.assert_array_equal(frame.image[:, W:], source.images["right"])
        st = live.frame_state(frame.capture_ns)
        p = np.array(st["target_in_world"])
        assert np.linalg.norm(p - target) < 1e-3
        # each eye's anchor pixel is the target's projection through that camera (OpenCV as the oracle)
        for eye, cam in (("left", vp.left), ("right", vp.right)):
            cfw = cam.camera_from_world
            uv, _ = cv2.projectPoints(p[None], cv2.Rodrigues(cfw[:3, :3])[0], cfw[:3, 3], cam.K, cam.dist)
            np.testing.assert_allclose(st["anchors"][eye]["pixel"], uv.reshape(2), atol=2e-3)
            # the anchor lies on that eye's ray through the pixel, at the target's distance from the camera
            off = np.array(st["anchors"][eye]["offset_in_sphere_m"])
            q = cfw[:3, :3] @ p + cfw[:3, 3]
            np.testing.assert_allclose(off, q, atol=2e-3)
        # A3: the offset from the machine in the rig frame (x forward, y left, z up)
        np.testing.assert_allclose(st["xyz_m"], p, atol=1e-3)
        # A2: the target's cell first (1 m cells, 16 x 16, forward up, left at column 0)
        row, col = st["grid"]["cells"][0]
        assert (row, col) == (8 - 1 - math.floor(p[0]), 8 - 1 - math.floor(p[1]))
    finally:
        pairs.close()


def test_a_rig_without_a_pair_is_refused_by_make_immersive():
    from teleview.console.immersive_app import make_immersive

    mono = Rig("mono", {"left": CameraSpec(_camera("left", 0.0))})

    class _Mono(_Rig):
        closed = False

        def close(self):
            self.closed = True

    src = _Mono(mono)
    with pytest.raises(StereoPairError, match="no stereo pair"):
        make_immersive(source=src, port=0)
    assert src.closed  # nothing left open


# -- in the browser ----------------------------------------------------------------------------------------------
def _display_oracle(cam: CameraModel, point, hw: int, h: int, vfov_deg: float):
    f = (h / 2) / math.tan(math.radians(vfov_deg) / 2)
    x, y, z = cam.camera_from_world[:3, :3] @ point + cam.camera_from_world[:3, 3]
    return np.array([hw / 2 + f * x / z - 0.5, h / 2 + f * y / z - 0.5]), f, z


@pytest.mark.slow
def test_live_pair_in_the_page_a1_where_the_target_projects_and_a3_inside_each_eye(artifacts_dir):
    from console_harness import RunningServer, browser_page
    from test_immersive_browser import VIEWPORT, _canvas, _centroid, _magenta

    from teleview.console.immersive_app import THREE_MODULE, make_immersive

    if not THREE_MODULE.is_file():
        pytest.skip("three.js not installed (make node)")
    rig = _rig()
    server = make_immersive(source=_Rig(rig), port=0, source_name="test rig")
    with RunningServer(server) as app, browser_page(VIEWPORT) as page:
        page.goto(app.url)
        page.wait_for_function(
            "window.immersive && window.immersive.summary().presented > 5 && window.immersive.summary().anchors",
            timeout=30_000,
        )
        s = page.evaluate("window.immersive.summary()")
        assert s["live"] is True and s["errors"] == 0
        assert page.is_disabled("#viewpoint")  # one pair: nothing to choose
        a1 = _canvas(page)
        page.screenshot(path=str(artifacts_dir / "immersive_live_a1.png"))
        h, w = a1.shape[:2]
        hw = w // 2
        # the page fits the whole image in each eye: the narrowest vertical field of view that holds its width
        tan_h = max(abs(-0.5 - (W - 1) / 2), abs(W - 0.5 - (W - 1) / 2)) / F
        tan_v = max(abs(-0.5 - (H - 1) / 2), abs(H - 0.5 - (H - 1) / 2)) / F
        assert s["eye_aspect"] == pytest.approx(hw / h, rel=0.01)
        need = 2 * math.degrees(math.atan(max(tan_v, tan_h / s["eye_aspect"])))
        assert s["eye_vfov_deg"] == pytest.approx(need, abs=0.05)
        point = np.array(app.server.task.latest_state()["target_in_world"])
        vp = app.server.task.viewpoints["rig"]
        exp_l, f, z = _display_oracle(vp.left, point, hw, h, s["eye_vfov_deg"])
        exp_r, _, _ = _display_oracle(vp.right, point, hw, h, s["eye_vfov_deg"])
        mask = _magenta(a1)
        assert mask[:, :hw].sum() > 10 and mask[:, hw:].sum() > 10, "A1 ring not in both eyes"
        got_l, got_r = _centroid(mask[:, :hw]), _centroid(mask[:, hw:])
        np.testing.assert_allclose(got_l, exp_l, atol=1.5)
        np.testing.assert_allclose(got_r, exp_r, atol=1.5)
        assert got_l[0] - got_r[0] == pytest.approx(f * vp.baseline_m / z, abs=1.0)

        # A3: the label (cyan text on a dark box) whole in each eye, though the target is near the image's right
        # edge, and the same label in both: the same extent
        page.select_option("#augmentation", "A3")
        n = page.evaluate("window.immersive.summary().presented")
        page.wait_for_function(f"window.immersive.summary().presented > {n + 3}", timeout=20_000)
        a3 = _canvas(page)
        cv2.imwrite(str(artifacts_dir / "immersive_live_a3.png"), cv2.cvtColor(a3, cv2.COLOR_RGB2BGR))
        cyan = (a3[..., 0] < 150) & (a3[..., 1] > 150) & (a3[..., 2] > 150)
        counts = []
        for x0 in (0, hw):
            eye = cyan[:, x0 : x0 + hw]
            v, u = np.nonzero(eye)
            assert len(u) > 25, "no A3 text in this eye"
            assert u.min() > 2 and u.max() < hw - 3 and v.min() > 2 and v.max() < h - 3, (u.min(), u.max())
            counts.append((u.max() - u.min(), v.max() - v.min()))
        # the whole text in both eyes: the same extent (a label cut at an edge is narrower in that eye)
        assert abs(counts[0][0] - counts[1][0]) <= 8 and abs(counts[0][1] - counts[1][1]) <= 3, counts
        snap = app.server.snapshot()
        assert snap["control_errors"] == 0 and snap["task"]["drive_ignored"] == 0  # the page drives nothing
