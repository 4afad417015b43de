"""KITTI folders as sources: the object benchmark layout and the raw-data drive layout.

Both deliver :class:`Frame` (RGB uint8, read with OpenCV, BGR converted to RGB; KITTI's grey cameras 0 and 1 come as
three equal channels) and :class:`Scan` (Velodyne ``.bin``: float32 x, y, z, reflectance; ``intensity`` is the
reflectance) in capture-time order. Camera ``image_0N`` is rig camera ``camN``; the lidar is ``velodyne``.

- :class:`KittiObjectSource` ``(root)``: ``root/calib/*.txt``, ``image_2/*.png``, ``velodyne/*.bin`` and, where present,
  ``image_3/``, ``image_0/``, ``image_1/``. The benchmark's frames are unrelated snapshots without times: frame k
  (k-th in name order) is given capture time ``k * 100 ms`` (KITTI's 10 Hz) and every sensor of a frame the same
  time (scan first). Each frame has its own calibration and image size: :meth:`KittiObjectSource.rig_at`, and each
  :class:`Frame` carries it (``Frame.rig``, one Rig object per frame index); ``rig`` is frame 0's.
- :class:`KittiRawSource` ``(drive_dir, calib_dir)``: ``image_0N/data/*.png`` with ``image_0N/timestamps.txt``,
  ``velodyne_points/data/*.bin`` with ``timestamps_start.txt`` (sweep start, the scan's ``capture_ns``),
  ``timestamps_end.txt`` and ``timestamps.txt`` (the moment the laser faces forward and the cameras fire).
  Timestamps ``YYYY-MM-DD HH:MM:SS.fffffffff`` become integer ns since 1970 reading the clock time as UTC (KITTI
  writes local time without a zone; differences are exact). Per-point times are estimated from each point's
  azimuth: the HDL-64E turns clockwise seen from above, starting facing backwards, so a point at azimuth ``phi``
  (``atan2(y, x)``) was measured at ``start + (end - start) * (pi - phi) / (2 pi)`` (forward = mid-sweep, which is
  where KITTI's ``timestamps.txt`` lies).

A source's rig holds the sensors it delivers: the cameras whose ``image_N`` folders it reads and the ``velodyne``
when it reads scans (KITTI's calibration files describe all four cameras, most folders hold ``image_2`` only).
"""

from __future__ import annotations

import calendar
import datetime
import heapq
import re
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from teleview.rig import (
    Rig,
    RigError,
    kitti_object_rig,
    kitti_raw_rig,
    read_kitti_object_calib,
    read_kitti_raw_calib,
)
from teleview.rig.kitti import KittiObjectCalib, png_size

from .source import Sample, Source
from .types import Frame, Scan, SensorDataError, StreamInfo

__all__ = [
    "KittiObjectSource",
    "KittiRawSource",
    "read_velodyne_bin",
    "read_image_rgb",
    "parse_kitti_timestamp",
    "read_kitti_timestamps",
]

OBJECT_PERIOD_NS = 100_000_000
_TS = re.compile(r"^(\d{4})-(\d{2})-(\d{2}) (\d{2}):(\d{2}):(\d{2})(?:\.(\d{1,9}))?$")


def read_velodyne_bin(path: str | Path) -> tuple[np.ndarray, np.ndarray]:
    """(points (N, 3) float32 metres in the Velodyne frame, reflectance (N,) float32) from a KITTI ``.bin``."""
    p = Path(path)
    try:
        nbytes = p.stat().st_size
        raw = np.fromfile(p, dtype="<f4")
    except OSError as exc:
        raise SensorDataError(f"{p}: cannot read Velodyne scan ({exc.strerror})") from None
    if nbytes % 16:
        raise SensorDataError(
            f"{p}: {nbytes} bytes is not a whole number of points (expected 16 bytes per point: float32 x y z "
            "reflectance)"
        )
    pts = raw.reshape(-1, 4)
    return np.ascontiguousarray(pts[:, :3]), np.ascontiguousarray(pts[:, 3])


def read_image_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB from an image file (grey images as three equal channels); a missing or damaged
    file is a SensorDataError naming it."""
    from .images import read_image_rgb as read

    return read(path)


def parse_kitti_timestamp(text: str, where: str = "<string>") -> int:
    """One KITTI raw timestamp ``YYYY-MM-DD HH:MM:SS.fffffffff`` to integer ns since 1970 (the clock time read as
    UTC); a :class:`SensorDataError` naming ``where`` otherwise."""
    s = text.strip()
    m = _TS.match(s)
    if not m:
        raise SensorDataError(f"{where}: expected 'YYYY-MM-DD HH:MM:SS.fffffffff', got {s[:40]!r}")
    y, mo, d, h, mi, sec = (int(g) for g in m.groups()[:6])
    try:
        datetime.datetime(y, mo, d, h, mi, sec)
    except ValueError as exc:
        raise SensorDataError(f"{where}: not a valid date and time: {s!r} ({exc})") from None
    whole = calendar.timegm((y, mo, d, h, mi, sec, 0, 0, 0))
    return whole * 1_000_000_000 + int((m.group(7) or "0").ljust(9, "0"))


def read_kitti_timestamps(path: str | Path, strictly_increasing: bool = False) -> np.ndarray:
    """KITTI raw ``timestamps*.txt`` (one :func:`parse_kitti_timestamp` line per frame, blank lines ignored) to
    (N,) int64 ns. ``strictly_increasing``: a line not after the one before is an error too (for measuring sync;
    replay takes the times as they are). Errors are :class:`SensorDataError` naming the file and line."""
    p = Path(path)
    if not p.is_file():
        raise SensorDataError(
            f"{p}: no such timestamp file (expected KITTI lines 'YYYY-MM-DD HH:MM:SS.fffffffff')"
        )
    out: list[int] = []
    for lineno, line in enumerate(p.read_text(encoding="utf-8", errors="replace").splitlines(), 1):
        if not line.strip():
            continue
        out.append(parse_kitti_timestamp(line, f"{p}:{lineno}"))
        if strictly_increasing and len(out) > 1 and out[-1] <= out[-2]:
            raise SensorDataError(
                f"{p}:{lineno}: timestamps out of order: {line.strip()!r} is not after the previous line "
                f"({(out[-1] - out[-2]) / 1e6:+.3f} ms); expected strictly increasing capture times"
            )
    if not out:
        raise SensorDataError(f"{p}: empty timestamp file (expected one timestamp per frame)")
    return np.array(out, dtype=np.int64)


def _delivered(rig: Rig, cameras: list[str], lidar: bool) -> Rig:
    """``rig`` cut down to the sensors a source delivers."""
    return replace(
        rig,
        cameras={n: rig.cameras[n] for n in cameras},
        lidars=dict(rig.lidars) if lidar else {},
    )


def _heap_source_read(src) -> Sample | None:
    if not src._heap:
        src.finished = True
        return None
    _, _, _, make = heapq.heappop(src._heap)
    return make()


# -- object benchmark ----------------------------------------------------------------------------------------------
class KittiObjectSource(Source):
    """The KITTI object benchmark layout (``calib/``, ``image_2/``, ``velodyne/`` [, ``image_3/``, ...])."""

    def __init__(self, root: str | Path, cameras: tuple[str, ...] | None = None, lidar: bool = True) -> None:
        self.root = Path(root)
        calib_dir = self.root / "calib"
        if not calib_dir.is_dir():
            raise RigError(
                f"{calib_dir}: folder not found (a KITTI object root holds calib/, image_2/, velodyne/)"
            )
        self.frame_ids = sorted(p.stem for p in calib_dir.glob("*.txt"))
        if not self.frame_ids:
            raise RigError(f"{calib_dir}: no calibration files (expected NNNNNN.txt, one per frame)")
        present = [i for i in range(4) if (self.root / f"image_{i}").is_dir()]
        if cameras is None:
            cams = [f"cam{i}" for i in present]
        else:
            cams = list(cameras)
            for c in cams:
                if c not in ("cam0", "cam1", "cam2", "cam3"):
                    raise ValueError(f"KittiObjectSource: camera {c!r} unknown; KITTI has cam0..cam3")
                if int(c[3]) not in present:
                    raise SensorDataError(
                        f"{self.root / ('image_' + c[3])}: folder not found (camera {c} asked for)"
                    )
        self.camera_names = cams
        self.has_lidar = lidar and (self.root / "velodyne").is_dir()
        if lidar and not self.has_lidar:
            raise SensorDataError(
                f"{self.root / 'velodyne'}: folder not found (pass lidar=False for images only)"
            )
        for fid in self.frame_ids:  # fail early, naming the first missing file
            for c in self.camera_names:
                self._image_path(c, fid, check=True)
            if self.has_lidar and not (self.root / "velodyne" / f"{fid}.bin").is_file():
                raise SensorDataError(
                    f"{self.root / 'velodyne' / (fid + '.bin')}: missing (calib/{fid}.txt has no scan)"
                )
        self._calibs: dict[str, KittiObjectCalib] = {}
        self._rigs: dict[int, Rig] = {}
        self.rig = self.rig_at(0)
        self._heap: list = []
        for k, fid in enumerate(self.frame_ids):
            t = k * OBJECT_PERIOD_NS
            if self.has_lidar:
                self._heap.append((t, 0, k, lambda k=k, fid=fid, t=t: self._scan(k, fid, t)))
            for j, c in enumerate(self.camera_names, 1):
                self._heap.append((t, j, k, lambda k=k, fid=fid, t=t, c=c: self._frame(c, k, fid, t)))
        heapq.heapify(self._heap)

    def _image_path(self, camera: str, fid: str, check: bool = False) -> Path:
        path = self.root / f"image_{camera[3]}" / f"{fid}.png"
        if check and not path.is_file():
            raise SensorDataError(f"{path}: missing (calib/{fid}.txt has no image for {camera})")
        return path

    def calib_at(self, index: int) -> KittiObjectCalib:
        """The raw calibration matrices of frame ``index`` (position in :attr:`frame_ids`)."""
        fid = self.frame_ids[index]
        if fid not in self._calibs:
            self._calibs[fid] = read_kitti_object_calib(self.root / "calib" / f"{fid}.txt")
        return self._calibs[fid]

    def rig_at(self, index: int) -> Rig:
        """Frame ``index``'s rig (each object-benchmark frame has its own calibration and image size), with the
        cameras and lidar this source delivers; the same object every call, and the one the frame carries."""
        if index not in self._rigs:
            fid = self.frame_ids[index]
            size = None
            for c in self.camera_names or ["cam2"]:
                size = png_size(self._image_path(c, fid))
                if size:
                    break
            full = kitti_object_rig(self.calib_at(index), image_size=size)
            self._rigs[index] = _delivered(full, self.camera_names, self.has_lidar)
        return self._rigs[index]

    def _scan(self, k: int, fid: str, t: int) -> Scan:
        pts, refl = read_velodyne_bin(self.root / "velodyne" / f"{fid}.bin")
        return Scan(points=pts, lidar="velodyne", capture_ns=t, seq=k, intensity=refl)

    def _frame(self, camera: str, k: int, fid: str, t: int) -> Frame:
        path = self._image_path(camera, fid)
        image = read_image_rgb(path)
        rig = self.rig_at(k)
        size = rig.camera(camera).size
        if (image.shape[1], image.shape[0]) != size:
            raise SensorDataError(
                f"{path}: {image.shape[1]}x{image.shape[0]} pixels, but frame {fid}'s first camera image is "
                f"{size[0]}x{size[1]}; every camera of one frame must have the same size"
            )
        return Frame(image, camera, t, k, rig=rig)

    def read(self, timeout_s: float | None = None) -> Sample | None:
        return _heap_source_read(self)

    def streams(self) -> list[StreamInfo]:
        n = len(self.frame_ids)
        out = [StreamInfo(c, "camera", self.rig.cameras[c].rate_hz, {"frames": n}) for c in self.camera_names]
        if self.has_lidar:
            out.append(StreamInfo("velodyne", "lidar", self.rig.lidars["velodyne"].rate_hz, {"frames": n}))
        return out

    def __len__(self) -> int:
        return len(self.frame_ids) * (len(self.camera_names) + int(self.has_lidar))


# -- raw data ------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Stream:
    name: str
    kind: str
    files: list[Path]
    times_ns: np.ndarray
    end_ns: np.ndarray | None = None


def _stream_files(data_dir: Path, pattern: str, stamps: Path) -> tuple[list[Path], np.ndarray]:
    files = sorted(data_dir.glob(pattern))
    times = read_kitti_timestamps(stamps)
    if len(files) > len(times):
        raise SensorDataError(
            f"{stamps}: {len(times)} timestamps for {len(files)} files in {data_dir}; expected one line per file"
        )
    # KITTI's timestamp files list every frame of the drive; data folders may hold a prefix of them
    idx = []
    for f in files:
        if not f.stem.isdigit():
            raise SensorDataError(f"{f}: expected a frame number as file name (0000000000{f.suffix})")
        i = int(f.stem)
        if i >= len(times):
            raise SensorDataError(
                f"{stamps}: no timestamp for frame {i} ({f.name}); it has {len(times)} lines"
            )
        idx.append(i)
    return files, times[np.array(idx, dtype=np.int64)] if idx else np.zeros(0, np.int64)


class KittiRawSource(Source):
    """A KITTI raw drive folder (``image_0N/``, ``velodyne_points/``) with its date's calibration folder.

    ``rectified``: whether the images are rectified (KITTI's ``_sync`` data) or not (``_extract``); by default from
    the first image's size (``S_rect_xx`` vs ``S_xx``), else from the folder name (``_extract`` = unrectified).
    """

    def __init__(self, drive_dir: str | Path, calib_dir: str | Path, rectified: bool | None = None) -> None:
        self.drive_dir = Path(drive_dir)
        if not self.drive_dir.is_dir():
            raise SensorDataError(f"{self.drive_dir}: folder not found (expected a KITTI raw drive folder)")
        self._streams: list[_Stream] = []
        for i in range(4):
            folder = self.drive_dir / f"image_{i:02d}"
            if folder.is_dir():
                files, times = _stream_files(folder / "data", "*.png", folder / "timestamps.txt")
                self._streams.append(_Stream(f"cam{i}", "camera", files, times))
        velo = self.drive_dir / "velodyne_points"
        if velo.is_dir():
            start = velo / "timestamps_start.txt"
            files, times = _stream_files(
                velo / "data", "*.bin", start if start.is_file() else velo / "timestamps.txt"
            )
            end = None
            if (velo / "timestamps_end.txt").is_file() and start.is_file():
                _, end = _stream_files(velo / "data", "*.bin", velo / "timestamps_end.txt")
            self._streams.append(_Stream("velodyne", "lidar", files, times, end))
        if not self._streams:
            raise SensorDataError(
                f"{self.drive_dir}: no image_0N/ or velodyne_points/ folders (a KITTI raw drive)"
            )
        if rectified is None:
            rectified = not self.drive_dir.name.endswith("_extract")
        calib = read_kitti_raw_calib(calib_dir)
        self.calib = calib
        first = next((s for s in self._streams if s.kind == "camera" and s.files), None)
        if first is not None:
            size = png_size(first.files[0])
            cam = calib.cameras.get(int(first.name[3]))
            if size and cam is not None:
                if size == cam.size_rect:
                    rectified = True
                elif size == cam.size:
                    rectified = False
        self.rectified = rectified
        full = kitti_raw_rig(calib, rectified=rectified)
        for s in self._streams:
            if s.kind == "camera" and s.name not in full.cameras:
                raise RigError(
                    f"{calib.folder}: camera {s.name} has images in {self.drive_dir} but no calibration"
                )
        self.rig = _delivered(
            full,
            [s.name for s in self._streams if s.kind == "camera"],
            any(s.kind == "lidar" for s in self._streams),
        )
        self._heap = []
        for order, s in enumerate(self._streams):
            for k, t in enumerate(s.times_ns):
                self._heap.append((int(t), order, k, lambda s=s, k=k: self._load(s, k)))
        heapq.heapify(self._heap)

    def _load(self, s: _Stream, k: int) -> Sample:
        path, t = s.files[k], int(s.times_ns[k])
        seq = int(path.stem)
        if s.kind == "camera":
            return Frame(read_image_rgb(path), s.name, t, seq)
        pts, refl = read_velodyne_bin(path)
        time_ns = None
        if s.end_ns is not None and len(pts):
            phi = np.arctan2(pts[:, 1].astype(np.float64), pts[:, 0].astype(np.float64))
            frac = (np.pi - phi) / (2 * np.pi)
            time_ns = t + np.round(frac * float(int(s.end_ns[k]) - t)).astype(np.int64)
        return Scan(points=pts, lidar="velodyne", capture_ns=t, seq=seq, intensity=refl, time_ns=time_ns)

    def read(self, timeout_s: float | None = None) -> Sample | None:
        return _heap_source_read(self)

    def streams(self) -> list[StreamInfo]:
        out = []
        for s in self._streams:
            rate = self.rig.cameras[s.name].rate_hz if s.kind == "camera" else self.rig.lidars[s.name].rate_hz
            if len(s.times_ns) > 1:
                rate = float((len(s.times_ns) - 1) / ((s.times_ns[-1] - s.times_ns[0]) * 1e-9))
            out.append(StreamInfo(s.name, s.kind, rate, {"frames": len(s.files)}))
        return out

    def __len__(self) -> int:
        return sum(len(s.files) for s in self._streams)
