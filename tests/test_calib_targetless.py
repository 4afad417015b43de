"""The textured scene renderer behind the targetless (SfM) dolly views. Oracle: CameraModel.project (itself pinned
to cv2.projectPoints) of points on the plane must land where the rendered image shows their texture value. The SfM
run itself takes minutes: benchmarks/bench_calib_targetless.py."""

from __future__ import annotations

import numpy as np

from teleview.calibration.targetless import TexturedPlane, render
from teleview.geometry import CameraModel, as_transform, look_at


def test_render_puts_plane_points_where_the_camera_projects_them(rng):
    # texture: value = column index scaled, so a rendered grey level tells the texture column it came from
    tw, th = 256, 128
    texture = np.tile(np.arange(tw, dtype=np.float64), (th, 1)).astype(np.uint8)
    plane = TexturedPlane(as_transform(np.eye(3), [0.0, 0.0, 0.0]), (2.0, 1.0), texture)
    cam = CameraModel(
        "c",
        320,
        240,
        np.array([[260.0, 0, 161], [0, 258, 119], [0, 0, 1]]),
        np.array([-0.15, 0.03, 0.001, -0.0005, 0]),
        look_at([0.2, -0.1, -2.0], [0.0, 0.0, 0.0], up_in_world=(0, -1, 0)),
    )
    img = render(cam, [plane], background=255)
    # sample points on the plane away from its border
    u = rng.uniform(-0.8, 0.8, 200)
    v = rng.uniform(-0.4, 0.4, 200)
    px, depth = cam.project(np.column_stack([u, v, np.zeros_like(u)]))
    inside = cam.in_image(px, 2.0) & (depth > 0)
    assert inside.sum() > 100
    cols = np.round(px[inside, 0]).astype(int)
    rows = np.round(px[inside, 1]).astype(int)
    expected = ((u[inside] / 2.0) + 0.5) * tw - 0.5  # texture column, pixel-centre convention
    # half a pixel of rounding in the image is under a texture column here (256 columns over ~180 px)
    assert np.median(np.abs(img[rows, cols] - expected)) < 1.0
    assert np.max(np.abs(img[rows, cols] - expected)) < 3.0
    # and outside the plane the background shows
    assert img[0, 0] == 255 or img[-1, -1] == 255


def test_opencv_features_enter_the_colmap_database_in_colmap_form(tmp_path, rng):
    """Keypoints and descriptors written for COLMAP's matcher: positions are OpenCV's SIFT positions (oracle:
    cv2.SIFT on the same image) shifted by +0.5 px into COLMAP's corner convention, and scaled back when the
    image was downscaled; descriptors are RootSIFT bytes (L1-normalised, square-rooted, times 512)."""
    import cv2
    import pycolmap

    from teleview.calibration.targetless import _opencv_features

    img = cv2.GaussianBlur(rng.integers(0, 255, (240, 320)).astype(np.uint8), (0, 0), 2.0)
    cv2.imwrite(str(tmp_path / "a.png"), img)
    reader = pycolmap.ImageReaderOptions()
    reader.camera_model = "OPENCV"
    for max_size, factor in ((1000, 1.0), (160, 0.5)):
        db = tmp_path / f"db{max_size}.db"
        _opencv_features(db, tmp_path, ["a.png"], pycolmap.CameraMode.PER_IMAGE, reader, max_size, 300)
        small = (
            img
            if factor == 1.0
            else cv2.resize(img, None, fx=factor, fy=factor, interpolation=cv2.INTER_AREA)
        )
        kps, desc = cv2.SIFT_create(nfeatures=300).detectAndCompute(small, None)
        database = pycolmap.Database.open(db)
        image = database.read_all_images()[0]
        stored = np.asarray(database.read_keypoints(image.image_id))
        stored_desc = np.asarray(database.read_descriptors(image.image_id).data)
        database.close()
        expected = (np.array([k.pt for k in kps]) + 0.5) / factor
        np.testing.assert_allclose(stored[:, :2], expected, atol=1e-3)
        root = np.sqrt(desc / desc.sum(axis=1, keepdims=True))
        np.testing.assert_array_equal(stored_desc, np.clip(np.round(512 * root), 0, 255).astype(np.uint8))
        assert stored_desc.max() > 50  # bytes, not a unit vector truncated to 0/1
