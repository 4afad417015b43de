"""Find a board's corners in images: chessboards with OpenCV's sector-based detector (sub-pixel), ChArUco boards
with ``cv2.aruco.CharucoDetector``. Pixels follow the project convention ((0, 0) = centre of the top-left pixel),
which is OpenCV's.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from .targets import CHARUCO, Board

__all__ = ["Detection", "DetectionSet", "detect_board", "detect_images"]


@dataclass(frozen=True, eq=False)
class Detection:
    """Corners of one board in one image: ``object_points`` (N, 3) metres in the board frame, ``image_points``
    (N, 2) pixels, ``ids`` (N,) corner ids, ``image_size`` (width, height)."""

    name: str
    object_points: np.ndarray
    image_points: np.ndarray
    ids: np.ndarray
    image_size: tuple[int, int]


@dataclass
class DetectionSet:
    """Detections of a batch of images and the images that were skipped, each with its reason."""

    detections: list[Detection] = field(default_factory=list)
    skipped: list[tuple[str, str]] = field(default_factory=list)


def _grey(image: np.ndarray) -> np.ndarray:
    import cv2

    img = np.asarray(image)
    if img.ndim == 3:
        img = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY)
    if img.dtype != np.uint8:
        raise ValueError(f"expected a uint8 image, got {img.dtype}")
    return img


def detect_board(image: np.ndarray, board: Board, name: str = "image") -> Detection | str:
    """Detect ``board`` in one (H, W[, 3]) uint8 image. Returns a :class:`Detection`, or a string saying why not."""
    import cv2

    grey = _grey(image)
    h, w = grey.shape
    obj_all = board.object_points()
    if board.kind == CHARUCO:
        detector = cv2.aruco.CharucoDetector(board.charuco_board())
        corners, ids, _marker_corners, marker_ids = detector.detectBoard(grey)
        if marker_ids is None or len(marker_ids) == 0:
            return "no ArUco markers of the board's dictionary found"
        if ids is None or len(ids) < 6:
            n = 0 if ids is None else len(ids)
            return f"only {n} ChArUco corners found (need at least 6)"
        ids = ids.reshape(-1).astype(np.int64)
        pts = corners.reshape(-1, 2).astype(np.float64)
        return Detection(name, obj_all[ids], pts, ids, (w, h))
    pts = _find_chessboard(grey, board.corner_grid)
    if pts is None:
        return f"no {board.corner_grid[0]}x{board.corner_grid[1]} chessboard found"
    pts = _canonical_order(grey, pts, board.corner_grid)
    return Detection(name, obj_all, pts, np.arange(len(pts)), (w, h))


def _find_chessboard(grey: np.ndarray, grid: tuple[int, int]) -> np.ndarray | None:
    """Sector-based detector (sub-pixel by construction), then its exhaustive mode; the classic detector plus
    ``cornerSubPix`` as the last resort. (The sector-based detector's accuracy mode triples its time for
    0.006 px RMS on the drawn-board test, so it is not used.)"""
    import cv2

    base = cv2.CALIB_CB_NORMALIZE_IMAGE
    for flags in (base, base | cv2.CALIB_CB_EXHAUSTIVE):
        found, corners = cv2.findChessboardCornersSB(grey, grid, flags=flags)
        if found:
            return corners.reshape(-1, 2).astype(np.float64)
    found, corners = cv2.findChessboardCorners(
        grey, grid, flags=cv2.CALIB_CB_ADAPTIVE_THRESH | cv2.CALIB_CB_NORMALIZE_IMAGE
    )
    if not found:
        return None
    criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 50, 1e-3)
    corners = cv2.cornerSubPix(grey, corners, (5, 5), (-1, -1), criteria)
    return corners.reshape(-1, 2).astype(np.float64)


def _canonical_order(grey: np.ndarray, pts: np.ndarray, grid: tuple[int, int]) -> np.ndarray:
    """Put the corners in one well-defined order whatever the detector chose.

    A chessboard's corner list is ambiguous up to a 180 degree turn. When columns + rows of the corner grid is odd
    the squares diagonally inside the first and the last corner differ in colour: we choose the order whose first
    corner has the dark one (the same colour as the board-corner square outside it). On a symmetric board we choose the order whose first corner is nearer the image's
    top-left (u + v smaller).
    """
    import cv2

    c, r = grid
    if (c + r) % 2 == 1:
        ys, xs = np.mgrid[0:r, 0:c]
        grid_xy = np.column_stack([xs.ravel(), ys.ravel()]).astype(np.float64)
        hmat, _ = cv2.findHomography(grid_xy, pts)
        if hmat is not None:
            probes = np.array([[0.5, 0.5], [c - 1.5, r - 1.5]], dtype=np.float64)
            uv = cv2.perspectiveTransform(probes[None], hmat)[0]
            vals = []
            for u, v in uv:
                iu, iv = int(round(u)), int(round(v))
                patch = grey[max(iv - 2, 0) : iv + 3, max(iu - 2, 0) : iu + 3]
                vals.append(float(patch.mean()) if patch.size else np.nan)
            if np.all(np.isfinite(vals)) and abs(vals[0] - vals[1]) > 10:
                return pts if vals[0] < vals[1] else pts[::-1].copy()
    return pts if pts[0].sum() <= pts[-1].sum() else pts[::-1].copy()


def detect_images(paths, board: Board, progress: bool = False, workers: int | None = None) -> DetectionSet:
    """Read and detect each image file; unreadable images and images without a board are listed in ``skipped``.

    Images are detected on ``workers`` threads (default: one per CPU; OpenCV's detectors release the GIL);
    the results keep the order of ``paths``."""
    import os
    from concurrent.futures import ThreadPoolExecutor

    from teleview.sensors.images import read_image
    from teleview.sensors.types import SensorDataError

    def one(p: Path):
        try:
            img = read_image(p, grey=True)
        except SensorDataError:
            return "cannot read image"
        return detect_board(img, board, name=str(p))

    out = DetectionSet()
    paths = [Path(p) for p in paths]
    n = workers if workers is not None else (os.cpu_count() or 1)
    with ThreadPoolExecutor(max_workers=max(1, n)) as pool:
        results = pool.map(one, paths)
        if progress:
            from rich.progress import track

            results = track(results, total=len(paths), description="detecting corners")
        for p, det in zip(paths, results, strict=True):
            if isinstance(det, str):
                out.skipped.append((str(p), det))
            else:
                out.detections.append(det)
    return out
