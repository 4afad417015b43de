"""Calibration targets (chessboards, ChArUco boards) and their TOML description.

Board frame: origin at the first inner corner, x along the board's columns, y along its rows, z into the board
(so a board facing the camera has z pointing away from it), metres. A board file looks like::

    [board]
    type = "chessboard"        # or "charuco"
    columns = 9                # inner corners along x (chessboard) / squares along x (charuco)
    rows = 6                   # inner corners along y (chessboard) / squares along y (charuco)
    square_m = 0.030
    # charuco only:
    marker_m = 0.022
    dictionary = "DICT_4X4_50"
"""

from __future__ import annotations

import tomllib
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from teleview.errors import UserError

__all__ = ["Board", "BoardError", "load_board", "board_from_dict"]

CHESSBOARD = "chessboard"
CHARUCO = "charuco"


class BoardError(UserError, ValueError):
    """A board description is missing, malformed or does not describe a board (the message names the file and field)."""


@dataclass(frozen=True)
class Board:
    """A planar calibration target.

    For a chessboard ``columns`` x ``rows`` counts inner corners; for a ChArUco board it counts squares (its
    corners are the (columns-1) x (rows-1) inner chessboard corners). Lengths in metres.
    """

    kind: str
    columns: int
    rows: int
    square_m: float
    marker_m: float = 0.0
    dictionary: str = "DICT_4X4_50"
    name: str = "board"

    @property
    def corner_grid(self) -> tuple[int, int]:
        """(columns, rows) of the corner grid whose points :meth:`object_points` lists."""
        if self.kind == CHARUCO:
            return self.columns - 1, self.rows - 1
        return self.columns, self.rows

    @property
    def n_corners(self) -> int:
        c, r = self.corner_grid
        return c * r

    def object_points(self) -> np.ndarray:
        """(N, 3) corner positions in the board frame, metres, row-major (OpenCV's and ChArUco's id order)."""
        c, r = self.corner_grid
        ys, xs = np.mgrid[0:r, 0:c]
        pts = np.column_stack([xs.ravel(), ys.ravel(), np.zeros(xs.size)]) * self.square_m
        return pts.astype(np.float64)

    def charuco_board(self):
        """The ``cv2.aruco.CharucoBoard`` (ChArUco boards only)."""
        import cv2

        if self.kind != CHARUCO:
            raise BoardError(f"board {self.name!r} is a {self.kind}, not a ChArUco board")
        dictionary = cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, self.dictionary))
        return cv2.aruco.CharucoBoard((self.columns, self.rows), self.square_m, self.marker_m, dictionary)


def board_from_dict(table: dict, source: str = "<dict>") -> Board:
    """Validate a parsed ``[board]`` table; ``source`` names the file in error messages."""
    import cv2

    if "board" not in table or not isinstance(table["board"], dict):
        raise BoardError(
            f"{source}: no [board] table; a board file needs [board] with type, columns, rows, square_m"
        )
    b = table["board"]
    kind = b.get("type")
    if kind not in (CHESSBOARD, CHARUCO):
        raise BoardError(f"{source}: board.type must be 'chessboard' or 'charuco', got {kind!r}")

    def _int(field: str, minimum: int) -> int:
        v = b.get(field)
        if not isinstance(v, int) or isinstance(v, bool) or v < minimum:
            raise BoardError(f"{source}: board.{field} must be an integer >= {minimum}, got {v!r}")
        return v

    def _length(field: str) -> float:
        v = b.get(field)
        if not isinstance(v, int | float) or isinstance(v, bool) or not (0 < float(v) < 10):
            raise BoardError(f"{source}: board.{field} must be a length in metres in (0, 10), got {v!r}")
        return float(v)

    minimum = 3 if kind == CHESSBOARD else 3
    columns, rows = _int("columns", minimum), _int("rows", minimum)
    square = _length("square_m")
    marker, dictionary = 0.0, "DICT_4X4_50"
    if kind == CHARUCO:
        marker = _length("marker_m")
        if marker >= square:
            raise BoardError(
                f"{source}: board.marker_m ({marker}) must be smaller than board.square_m ({square})"
            )
        dictionary = b.get("dictionary", dictionary)
        if (
            not isinstance(dictionary, str)
            or not dictionary.startswith("DICT_")
            or not hasattr(cv2.aruco, dictionary)
        ):
            raise BoardError(
                f"{source}: board.dictionary must name a cv2.aruco dictionary (e.g. DICT_4X4_50), got {dictionary!r}"
            )
    known = {"type", "columns", "rows", "square_m", "marker_m", "dictionary", "name"}
    unknown = sorted(set(b) - known)
    if unknown:
        raise BoardError(f"{source}: unknown board field(s) {unknown}; expected some of {sorted(known)}")
    return Board(kind, columns, rows, square, marker, dictionary, str(b.get("name", Path(source).stem)))


def load_board(path: str | Path) -> Board:
    """Read a board TOML file (see the module docstring)."""
    p = Path(path)
    try:
        text = p.read_text()
    except OSError as exc:
        raise BoardError(f"{p}: cannot read board file ({exc.strerror})") from None
    try:
        table = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise BoardError(f"{p}: not valid TOML ({exc})") from None
    return board_from_dict(table, str(p))
