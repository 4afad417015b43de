"""Board files and corner detection. Oracle: boards drawn at a known homography (tests/test_calib_helpers.py), so the
true pixel position of every corner is known; OpenCV's classic detector as a second opinion on corner order."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from test_calib_helpers import render, tilted_homography

from teleview.calibration.detect import detect_board, detect_images
from teleview.calibration.targets import Board, BoardError, load_board

EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "calib"
CHESS = Board("chessboard", 9, 6, 0.03)
CHARUCO = Board("charuco", 5, 7, 0.04, 0.03)


def test_example_board_files_load():
    b = load_board(EXAMPLES / "opencv_stereo_chessboard.toml")
    assert (b.kind, b.corner_grid, b.square_m) == ("chessboard", (9, 6), 0.03)
    c = load_board(EXAMPLES / "charuco_5x7.toml")
    assert (c.kind, c.corner_grid, c.n_corners) == ("charuco", (4, 6), 24)
    # object points: row-major, x along columns, square spacing, planar
    pts = b.object_points()
    assert pts.shape == (54, 3)
    np.testing.assert_allclose(pts[1] - pts[0], [0.03, 0, 0])
    np.testing.assert_allclose(pts[9] - pts[0], [0, 0.03, 0])
    # the ChArUco corner ids follow OpenCV's board (its getChessboardCorners is the oracle); our origin is the first
    # inner corner, OpenCV's the board's outer corner, one square away on both axes
    opencv = np.asarray(c.charuco_board().getChessboardCorners(), dtype=np.float64)
    np.testing.assert_allclose(c.object_points(), opencv - [0.04, 0.04, 0], atol=1e-7)


@pytest.mark.parametrize(
    "text, message",
    [
        ("[camera]\nfx = 1\n", r"no \[board\] table"),
        ('[board]\ntype = "circles"\ncolumns = 4\nrows = 5\nsquare_m = 0.02\n', "board.type"),
        ('[board]\ntype = "chessboard"\ncolumns = 2\nrows = 5\nsquare_m = 0.02\n', "board.columns"),
        ('[board]\ntype = "chessboard"\ncolumns = 9\nrows = 6\nsquare_m = 30\n', "board.square_m"),
        ('[board]\ntype = "chessboard"\ncolumns = 9\nrows = 6\n', "board.square_m"),
        (
            '[board]\ntype = "chessboard"\ncolumns = 9\nrows = 6\nsquare_m = 0.03\nsquare_mm = 30\n',
            "unknown board field",
        ),
        ('[board]\ntype = "charuco"\ncolumns = 5\nrows = 7\nsquare_m = 0.04\nmarker_m = 0.05\n', "marker_m"),
        (
            '[board]\ntype = "charuco"\ncolumns = 5\nrows = 7\nsquare_m = 0.04\nmarker_m = 0.03\ndictionary = "DICT_9X9"\n',
            "board.dictionary",
        ),
        ("[board\ntype =", "not valid TOML"),
    ],
)
def test_board_file_that_does_not_describe_a_board_is_a_clear_error(tmp_path, text, message):
    p = tmp_path / "bad.toml"
    p.write_text(text)
    with pytest.raises(BoardError, match=message) as info:
        load_board(p)
    assert str(p) in str(info.value)


def test_missing_board_file_names_the_path(tmp_path):
    with pytest.raises(BoardError, match="cannot read board file"):
        load_board(tmp_path / "nope.toml")


@pytest.mark.parametrize("board", [CHESS, CHARUCO], ids=["chessboard", "charuco"])
@pytest.mark.parametrize("tilt_deg, roll_deg", [(0, 8), (25, 95), (-25, 188)])
def test_detection_is_subpixel_against_the_drawn_corners(board, tilt_deg, roll_deg):
    shift = (400, 500) if roll_deg > 150 else ((400, 90) if roll_deg > 90 else (120, 90))
    img, true = render(board, tilted_homography(tilt_deg, roll_deg=roll_deg, shift=shift))
    det = detect_board(img, board)
    assert not isinstance(det, str), det
    assert len(det.ids) == board.n_corners
    err = np.linalg.norm(det.image_points - true[det.ids], axis=1)
    # blurred, noisy rendering: sub-pixel means well under a pixel; measured ~0.05-0.1 px RMS
    assert np.sqrt(np.mean(err**2)) < 0.2
    assert err.max() < 0.5
    np.testing.assert_allclose(det.object_points, board.object_points()[det.ids])


def test_corner_order_is_the_same_whichever_way_up_the_board_is():
    """A chessboard list is ambiguous by a 180 degree turn; after canonical ordering corner 0 is the same physical
    corner for both detectors (the classic detector with cornerSubPix as the second opinion)."""
    from teleview.calibration.detect import _canonical_order

    for roll in (8, 188):
        shift = (400, 500) if roll > 150 else (120, 90)
        img, true = render(CHESS, tilted_homography(10, roll_deg=roll, shift=shift))
        ok, classic = cv2.findChessboardCorners(img, CHESS.corner_grid)
        assert ok
        classic = _canonical_order(img, classic.reshape(-1, 2).astype(np.float64), CHESS.corner_grid)
        det = detect_board(img, CHESS)
        assert np.linalg.norm(classic[0] - true[0]) < 1.0
        assert np.linalg.norm(det.image_points[0] - true[0]) < 0.5


def test_images_without_a_board_are_listed_with_the_reason(tmp_path):
    img, _ = render(CHESS, tilted_homography())
    good = tmp_path / "cam01.png"
    cv2.imwrite(str(good), img)
    blank = tmp_path / "cam02.png"
    cv2.imwrite(str(blank), np.full((480, 640), 128, np.uint8))
    broken = tmp_path / "cam03.png"
    broken.write_bytes(b"not a png")
    out = detect_images([good, blank, broken], CHESS)
    assert [d.name for d in out.detections] == [str(good)]
    reasons = dict(out.skipped)
    assert "no 9x6 chessboard found" in reasons[str(blank)]
    assert "cannot read image" in reasons[str(broken)]
    assert (
        detect_board(np.full((480, 640), 128, np.uint8), CHARUCO)
        == "no ArUco markers of the board's dictionary found"
    )


@pytest.mark.data
def test_parallel_detection_gives_the_serial_result_in_order(data_dir):
    """Threads change nothing but the time: the same corners, in the order of the paths (oracle: one worker)."""
    from teleview.calibration.detect import detect_images

    folder = data_dir / "calib" / "opencv_stereo"
    paths = (
        sorted(folder.glob("left*.jpg"))[:4]
        + [folder / "missing.jpg"]
        + sorted(folder.glob("right*.jpg"))[:3]
    )
    board = Board("chessboard", 9, 6, 0.030)
    one = detect_images(paths, board, workers=1)
    many = detect_images(paths, board, workers=3)
    assert (
        [d.name for d in one.detections]
        == [d.name for d in many.detections]
        == [str(p) for p in paths if p.exists()]
    )
    for a, b in zip(one.detections, many.detections, strict=True):
        np.testing.assert_array_equal(a.image_points, b.image_points)
    assert many.skipped == [(str(folder / "missing.jpg"), "cannot read image")]
