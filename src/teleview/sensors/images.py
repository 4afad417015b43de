"""Reading image files: the file is checked before a decoder sees it, so a damaged image is one clear
:class:`SensorDataError` naming the file (and no decoder chatter on stderr), never a traceback.

A PNG must have its signature, chunks whose lengths fit the file and whose CRCs match, and an IEND chunk; a JPEG
must start with SOI and end with EOI (a JPEG's entropy-coded data carries no checksum, so damage inside it is
found only when OpenCV cannot decode it).
"""

from __future__ import annotations

import struct
import zlib
from pathlib import Path

import numpy as np

from .types import SensorDataError

__all__ = ["image_problem", "read_image", "read_image_rgb"]

_PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"


def _png_problem(data: bytes) -> str | None:
    at = len(_PNG_SIGNATURE)
    while True:
        if at + 8 > len(data):
            return f"cut off at byte {len(data)} (no IEND chunk)"
        length, kind = struct.unpack(">I4s", data[at : at + 8])
        end = at + 12 + length
        if end > len(data):
            return f"chunk {kind!r} at byte {at} runs past the end of the file ({length} bytes long)"
        crc = struct.unpack(">I", data[end - 4 : end])[0]
        if zlib.crc32(data[at + 4 : end - 4]) != crc:
            return f"chunk {kind!r} at byte {at} is damaged (CRC mismatch)"
        if kind == b"IEND":
            return None
        at = end


def image_problem(data: bytes) -> str | None:
    """Why ``data`` is not a whole PNG or JPEG file, or None when it looks whole (other formats: None)."""
    if not data:
        return "empty file"
    if data.startswith(_PNG_SIGNATURE):
        return _png_problem(data)
    if data.startswith(b"\xff\xd8"):
        return None if b"\xff\xd9" in data[-4096:] else "a JPEG without its end marker (cut off?)"
    return None


def read_image(path: str | Path, *, grey: bool = False) -> np.ndarray:
    """The image at ``path`` as OpenCV reads it: (H, W, 3) uint8 BGR, or (H, W) with ``grey``."""
    import cv2

    p = Path(path)
    try:
        data = p.read_bytes()
    except OSError as exc:
        raise SensorDataError(f"{p}: cannot read image ({exc.strerror})") from None
    problem = image_problem(data)
    if problem is not None:
        raise SensorDataError(f"{p}: cannot read image: {problem}")
    img = cv2.imdecode(np.frombuffer(data, np.uint8), cv2.IMREAD_GRAYSCALE if grey else cv2.IMREAD_COLOR)
    if img is None:
        raise SensorDataError(f"{p}: cannot read image (not an image OpenCV decodes)")
    return img


def read_image_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an image file (grey images as three equal channels)."""
    import cv2

    return cv2.cvtColor(read_image(path), cv2.COLOR_BGR2RGB)
