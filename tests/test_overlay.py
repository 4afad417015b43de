"""Lidar points drawn into images: z-buffered (nearest wins), coloured by OpenCV's JET map."""

import cv2
import numpy as np

from teleview.geometry import CAMERA_FROM_LIDAR_AXES, CameraModel, invert
from teleview.views.overlay import draw_points, scan_pixels


def _jet(level: int) -> np.ndarray:
    return cv2.applyColorMap(np.array([[level]], np.uint8), cv2.COLORMAP_JET)[0, 0, ::-1]


def test_nearest_point_wins_and_colour_follows_depth():
    img = np.zeros((10, 10, 3), np.uint8)
    uv = np.array([[4.0, 5.0], [4.2, 4.9], [8.0, 1.0]])
    depth = np.array([20.0, 1.0, 30.0])
    out = draw_points(img, uv, depth, max_depth_m=30.0)
    level_near = int(255 - 1.0 / 30.0 * 255)  # by hand: the near point's level
    np.testing.assert_array_equal(out[5, 4], _jet(level_near))
    np.testing.assert_array_equal(out[1, 8], _jet(0))  # at max depth: level 0 (blue end)
    assert out.sum(axis=2).astype(bool).sum() == 2 and img.sum() == 0  # one pixel each, input untouched
    big = draw_points(img, uv[:1], depth[:1], radius_px=2)
    assert big.sum(axis=2).astype(bool).sum() == 9  # a 3x3 square


def test_scan_pixels_keeps_points_in_front_and_inside():
    cam = CameraModel("c", 64, 48, np.array([[40.0, 0, 31.5], [0, 40.0, 23.5], [0, 0, 1]]))
    rig_from_lidar = cam.world_from_camera @ CAMERA_FROM_LIDAR_AXES  # lidar co-located, looking the same way
    points = np.array([[5.0, 0.0, 0.0], [-5.0, 0.0, 0.0], [5.0, 50.0, 0.0], [np.nan, 0, 0]], np.float32)
    uv, depth = scan_pixels(points, cam, rig_from_lidar)
    np.testing.assert_allclose(uv, [[31.5, 23.5]])  # straight ahead: the principal point
    np.testing.assert_allclose(depth, [5.0])
    assert np.allclose(invert(rig_from_lidar) @ rig_from_lidar, np.eye(4))


def test_value_colours_are_the_depth_tiles_colours():
    """One colour map: value_colours over [near, far] gives exactly colourise_depth's colours for the same depths
    (oracle: colourise_depth, itself byte-equal to OpenCV's COLORMAP_JET), and reversed ends reverse it."""
    from teleview.views.overlay import colourise_depth, value_colours

    depth = np.linspace(0.05, 45.0, 1000, dtype=np.float32)
    np.testing.assert_array_equal(value_colours(depth, 0.0, 30.0), colourise_depth(depth[None, :], 30.0)[0])
    a, b = value_colours(np.array([0.0, 30.0]), 30.0, 0.0)
    np.testing.assert_array_equal(a, colourise_depth(np.array([[30.0]], np.float32))[0, 0])
    assert (b == value_colours(np.array([0.0]), 0.0, 30.0)[0]).all()
