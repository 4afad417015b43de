"""Record any :class:`~teleview.sensors.Source` to an MCAP file, and replay one as a Source.

The file (docs/recording.md) uses Foxglove's protobuf schemas, so Foxglove, Rerun and the ``mcap`` tools open it:

===========================  ==================================  ================================================
topic                        schema                              content
===========================  ==================================  ================================================
``/<camera>/image``          ``foxglove.CompressedImage``        JPEG (default) or PNG, ``frame_id`` = camera
``/<camera>/video``          ``foxglove.CompressedVideo``        H.264 instead of the images (``image_format="h264"``):
                                                                 Annex B, one frame per message, no B-frames,
                                                                 SPS and PPS before every key frame
``/<camera>/calibration``    ``foxglove.CameraCalibration``      K, D, P at the camera's first frame
``/<lidar>/points``          ``foxglove.PointCloud``             x, y, z, intensity (float32), time_offset_ns
                                                                 (float64, exact integer ns after the scan's
                                                                 ``capture_ns``), beam, column (int16)
``/tf``                      ``foxglove.FrameTransforms``        ``rig`` to each sensor, at the first sample
===========================  ==================================  ================================================

Every message's log time (and publish time) is its capture time in ns on the rig clock, and its sequence is the
sample's ``seq``. The rig travels in the file as ``rig.toml`` text: an attachment written right after the header
(and a ``teleview`` metadata record), so replay restores it.

Crash safety: schemas and channels are written outside chunks at the start, and every sample is its own chunk
(zstd, CRC-checked) flushed to the OS as soon as it is written, so a writer killed mid-recording leaves a file that
:class:`McapSource` reads up to its last complete sample. The reader needs no summary or footer; a chunk that fails
its CRC or does not decode, and a message that does not parse, is reported with its file offset and topic
(:attr:`McapSource.report`) and skipped.
"""

from __future__ import annotations

import functools
import heapq
import io
import mmap
import os
import struct
import time
import zlib
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.errors import UserError
from teleview.rig import Rig, RigError

from .source import Pacer, Sample, Source
from .types import Frame, Scan, StreamInfo

__all__ = [
    "McapWriter",
    "McapSource",
    "McapError",
    "McapReport",
    "Damage",
    "RecordStats",
    "record",
    "image_topic",
    "video_topic",
    "points_topic",
    "point_cloud_bytes",
    "point_cloud_schema",
    "scan_from_point_cloud",
    "IMAGE_FORMATS",
    "calibration_topic",
    "TF_TOPIC",
    "RIG_ATTACHMENT",
]

MAGIC = b"\x89MCAP0\r\n"
PROFILE = ""
LIBRARY = "teleview"
RIG_ATTACHMENT = "rig.toml"
TF_TOPIC = "/tf"
ROOT_FRAME = "rig"
_META_SENSOR = "teleview.sensor"
_META_KIND = "teleview.kind"

# MCAP opcodes (spec: https://mcap.dev/spec)
_OP_HEADER, _OP_FOOTER, _OP_SCHEMA, _OP_CHANNEL, _OP_MESSAGE, _OP_CHUNK = 0x01, 0x02, 0x03, 0x04, 0x05, 0x06
_OP_MESSAGE_INDEX, _OP_CHUNK_INDEX, _OP_ATTACHMENT, _OP_ATTACHMENT_INDEX = 0x07, 0x08, 0x09, 0x0A
_OP_STATISTICS, _OP_METADATA, _OP_METADATA_INDEX, _OP_SUMMARY_OFFSET, _OP_DATA_END = (
    0x0B,
    0x0C,
    0x0D,
    0x0E,
    0x0F,
)
_MAX_RECORD = 1 << 32  # 4 GiB: anything longer is a corrupt length field


class McapError(UserError, ValueError):
    """An MCAP file cannot be read or written as a teleview recording (the message names the file)."""


def image_topic(camera: str) -> str:
    return f"/{camera}/image"


def video_topic(camera: str) -> str:
    return f"/{camera}/video"


#: the metadata record written before each H.264 stream: camera, start_ns and the images' width and height
VIDEO_METADATA = "teleview.video"


def video_size(width: int, height: int) -> tuple[int, int]:
    """The size an image is coded at in an H.264 recording: the width rounded up to a multiple of 8, the height to
    an even number (the padding repeats the last column and row; replay crops it off)."""
    return -(-int(width) // 8) * 8, -(-int(height) // 2) * 2


#: how a recording stores camera images: one JPEG or PNG per frame, or an H.264 stream per camera
IMAGE_FORMATS = ("jpeg", "png", "h264")


def calibration_topic(camera: str) -> str:
    return f"/{camera}/calibration"


def points_topic(lidar: str) -> str:
    return f"/{lidar}/points"


# -- protobuf schemas ------------------------------------------------------------------------------------------
@functools.cache
def _pb():
    from foxglove_schemas_protobuf.CameraCalibration_pb2 import CameraCalibration
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from foxglove_schemas_protobuf.CompressedVideo_pb2 import CompressedVideo
    from foxglove_schemas_protobuf.FrameTransforms_pb2 import FrameTransforms
    from foxglove_schemas_protobuf.PackedElementField_pb2 import PackedElementField
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    return {
        "foxglove.CompressedImage": CompressedImage,
        "foxglove.CompressedVideo": CompressedVideo,
        "foxglove.CameraCalibration": CameraCalibration,
        "foxglove.PointCloud": PointCloud,
        "foxglove.FrameTransforms": FrameTransforms,
        "PackedElementField": PackedElementField,
    }


def _descriptor_set(message_class) -> bytes:
    """The serialized ``FileDescriptorSet`` of a message type and its imports, dependencies first (MCAP's
    ``protobuf`` schema encoding)."""
    from google.protobuf.descriptor_pb2 import FileDescriptorSet

    fds = FileDescriptorSet()
    seen: set[str] = set()

    def add(fd) -> None:
        if fd.name in seen:
            return
        seen.add(fd.name)
        for dep in fd.dependencies:
            add(dep)
        fd.CopyToProto(fds.file.add())

    add(message_class.DESCRIPTOR.file)
    return fds.SerializeToString()


def _stamp(msg_field, t_ns: int) -> None:
    msg_field.seconds, msg_field.nanos = divmod(int(t_ns), 1_000_000_000)


# numeric types of foxglove.PackedElementField
_NUMERIC = {1: "u1", 2: "i1", 3: "<u2", 4: "<i2", 5: "<u4", 6: "<i4", 7: "<f4", 8: "<f8"}
_SCAN_FIELDS = [("x", 7), ("y", 7), ("z", 7), ("intensity", 7), ("time_offset_ns", 8)]
_SCAN_OPTIONAL = [("beam", 4), ("column", 4)]


def _scan_dtype(with_beam: bool, with_column: bool) -> tuple[np.dtype, list[tuple[str, int]]]:
    fields = list(_SCAN_FIELDS)
    if with_beam:
        fields.append(_SCAN_OPTIONAL[0])
    if with_column:
        fields.append(_SCAN_OPTIONAL[1])
    return np.dtype([(n, _NUMERIC[t]) for n, t in fields]), fields


def point_cloud_bytes(scan: Scan, capture_ns: int | None = None) -> bytes:
    """A scan as one serialized ``foxglove.PointCloud`` (protobuf): frame id = the lidar, timestamp = its capture
    time (``capture_ns`` instead when given), fields x, y, z, intensity (float32), time_offset_ns (float64, each
    point's time after the timestamp) and, when the scan has them, beam and column (int16). The encoding of scans
    in recordings and on the transport's metadata channel."""
    t = scan.capture_ns if capture_ns is None else int(capture_ns)
    msg = _pb()["foxglove.PointCloud"]()
    _stamp(msg.timestamp, t)
    msg.frame_id = scan.lidar
    msg.pose.orientation.w = 1.0
    dtype, fields = _scan_dtype(scan.beam is not None, scan.column is not None)
    arr = np.empty(len(scan), dtype)
    arr["x"], arr["y"], arr["z"] = scan.points[:, 0], scan.points[:, 1], scan.points[:, 2]
    arr["intensity"] = scan.intensity
    arr["time_offset_ns"] = (scan.time_ns - scan.capture_ns).astype(np.float64)
    if scan.beam is not None:
        arr["beam"] = scan.beam
    if scan.column is not None:
        arr["column"] = scan.column
    for name, numeric in fields:
        f = msg.fields.add()
        f.name, f.offset, f.type = name, dtype.fields[name][1], numeric
    msg.point_stride = dtype.itemsize
    msg.data = arr.tobytes()
    return msg.SerializeToString()


def point_cloud_schema() -> bytes:
    """The ``foxglove.PointCloud`` schema as a serialized protobuf ``FileDescriptorSet`` (what MCAP and the
    Foxglove WebSocket protocol carry beside :func:`point_cloud_bytes` messages)."""
    return _descriptor_set(_pb()["foxglove.PointCloud"])


def scan_from_point_cloud(data: bytes, lidar: str | None, seq: int, capture_ns: int | None = None) -> Scan:
    """The Scan in a serialized ``foxglove.PointCloud`` (any field layout with x, y, z; intensity,
    time_offset_ns, beam and column when present). ``lidar`` None: the message's frame id; ``capture_ns`` None:
    its timestamp. A malformed message is a McapError saying what is wrong."""
    from google.protobuf.message import DecodeError

    msg = _pb()["foxglove.PointCloud"]()
    try:
        msg.ParseFromString(bytes(data))
    except DecodeError as exc:
        raise McapError(f"not a foxglove.PointCloud: {exc}") from None
    names, formats, offsets = [], [], []
    for f in msg.fields:
        if f.type not in _NUMERIC:
            raise McapError(f"field {f.name!r} has unknown numeric type {f.type}")
        names.append(f.name)
        formats.append(_NUMERIC[f.type])
        offsets.append(f.offset)
    stride = int(msg.point_stride)
    if not {"x", "y", "z"} <= set(names):
        raise McapError(f"point cloud lacks x, y, z fields (has {names})")
    if len(set(names)) != len(names):
        raise McapError(f"point cloud names a field twice ({names})")
    if stride <= 0 or len(msg.data) % stride:
        raise McapError(f"{len(msg.data)} data bytes are not a whole number of {stride}-byte points")
    for name, fmt, off in zip(names, formats, offsets, strict=True):
        if off < 0 or off + np.dtype(fmt).itemsize > stride:
            raise McapError(f"field {name!r} at offset {off} does not fit a {stride}-byte point")
    t = msg.timestamp.seconds * 1_000_000_000 + msg.timestamp.nanos if capture_ns is None else int(capture_ns)
    dtype = np.dtype({"names": names, "formats": formats, "offsets": offsets, "itemsize": stride})
    arr = np.frombuffer(msg.data, dtype)
    pts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float32)
    intensity = arr["intensity"].astype(np.float32) if "intensity" in names else None
    time_ns = t + np.rint(arr["time_offset_ns"]).astype(np.int64) if "time_offset_ns" in names else None
    beam = arr["beam"].astype(np.int16) if "beam" in names else None
    column = arr["column"].astype(np.int16) if "column" in names else None
    name = msg.frame_id if lidar is None else lidar
    return Scan(pts, name, t, seq, intensity=intensity, time_ns=time_ns, beam=beam, column=column)


# -- low-level record framing ----------------------------------------------------------------------------------
def _rec(opcode: int, body: bytes) -> bytes:
    return struct.pack("<BQ", opcode, len(body)) + body


def _s(text: str) -> bytes:
    b = text.encode()
    return struct.pack("<I", len(b)) + b


def _bytes(data: bytes) -> bytes:
    return struct.pack("<I", len(data)) + data


def _map(d: dict[str, str]) -> bytes:
    inner = b"".join(_s(k) + _s(v) for k, v in sorted(d.items()))
    return struct.pack("<I", len(inner)) + inner


class _Cursor:
    """Reads MCAP primitive fields from a bytes-like record body, raising McapError on overrun."""

    def __init__(self, buf, pos: int = 0, end: int | None = None) -> None:
        self.buf, self.pos, self.end = buf, pos, len(buf) if end is None else end

    def take(self, n: int) -> bytes:
        if n < 0 or self.pos + n > self.end:
            raise McapError(f"field of {n} bytes runs past the record end")
        out = bytes(self.buf[self.pos : self.pos + n])
        self.pos += n
        return out

    def u16(self) -> int:
        return struct.unpack("<H", self.take(2))[0]

    def u32(self) -> int:
        return struct.unpack("<I", self.take(4))[0]

    def u64(self) -> int:
        return struct.unpack("<Q", self.take(8))[0]

    def string(self) -> str:
        return self.take(self.u32()).decode("utf-8")

    def data32(self) -> bytes:
        return self.take(self.u32())

    def data64(self) -> bytes:
        return self.take(self.u64())

    def strmap(self) -> dict[str, str]:
        n = self.u32()
        sub = _Cursor(self.buf, self.pos, self.pos + n)
        if sub.end > self.end:
            raise McapError("map runs past the record end")
        out = {}
        while sub.pos < sub.end:
            k = sub.string()
            out[k] = sub.string()
        self.pos = sub.end
        return out


# -- writing ---------------------------------------------------------------------------------------------------
@dataclass
class RecordStats:
    """What a recording holds: samples per sensor, bytes written, capture-time span (ns), wall time (s)."""

    path: Path
    samples: Counter = field(default_factory=Counter)
    bytes_written: int = 0
    first_ns: int | None = None
    last_ns: int | None = None
    wall_s: float = 0.0
    dropped: int = 0

    @property
    def total(self) -> int:
        return sum(self.samples.values())

    @property
    def span_s(self) -> float:
        return 0.0 if self.first_ns is None else (self.last_ns - self.first_ns) / 1e9


class McapWriter:
    """Writes frames and scans of ``rig`` to ``path`` (see the module doc for the layout).

    ``image_format`` is ``"jpeg"`` (``jpeg_quality`` 0-100), ``"png"`` (lossless) or ``"h264"``: one H.264 stream
    per camera, made by ``video_encoder(width, height, fps)`` (an object whose ``encode(image, capture_ns)`` returns
    access units with ``data`` and ``capture_ns``, and ``close()``; :mod:`teleview.sources.video` builds one on the
    GStreamer encoder). An image is coded at :func:`video_size` (its last column and row repeated up to a width that
    is a multiple of 8 and an even height); a ``teleview.video`` metadata record before each stream (a camera's
    first frame, and each change of image size, which starts a new stream at a key frame) keeps the size the
    replay crops back to. ``compression`` of the
    chunks that hold scans and small records (images are stored as they are encoded) is ``"zstd"``, ``"lz4"`` or ``""``. ``fsync=True`` also forces each sample to the disk (power
    loss), not only to the OS (a process crash). Use as a context manager or call :meth:`close`.
    """

    def __init__(
        self,
        path: str | Path,
        rig: Rig,
        *,
        image_format: str = "jpeg",
        jpeg_quality: int = 90,
        compression: str = "zstd",
        fsync: bool = False,
        metadata: dict[str, str] | None = None,
        video_encoder: Callable | None = None,
    ) -> None:
        from teleview.rig.toml_io import rig_to_toml

        if image_format not in IMAGE_FORMATS:
            raise McapError(f"{path}: image_format must be 'jpeg', 'png' or 'h264', got {image_format!r}")
        if image_format == "h264" and video_encoder is None:
            raise McapError(
                f"{path}: image_format 'h264' needs a video_encoder (teleview.sources.video.h264_encoder)"
            )
        if compression not in ("zstd", "lz4", ""):
            raise McapError(f"{path}: compression must be 'zstd', 'lz4' or '', got {compression!r}")
        self.path = Path(path)
        self.rig = rig
        self.image_format = image_format
        self.jpeg_quality = int(jpeg_quality)
        self._video_encoder = video_encoder
        self._encoders: dict[str, tuple[tuple[int, int], object]] = {}  # camera -> (padded size, encoder)
        self._video_seqs: dict[str, list[int]] = {}
        self.compression = compression
        self.fsync = fsync
        self.stats = RecordStats(self.path)
        self._pb = _pb()
        # A new file is written in place, so a crash keeps every sample written so far; an existing file is
        # replaced only by a complete recording (written under a temporary name, renamed when closed).
        self._partial: Path | None = None
        if self.path.exists():
            from teleview.files import partial_path

            self._partial = partial_path(self.path)
            self._f = open(self._partial, "wb")  # noqa: SIM115 - closed in close()
        else:
            self._f = open(self.path, "xb")  # noqa: SIM115 - closed in close()
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, int] = {}
        self._schema_records: list[bytes] = []
        self._channel_records: list[bytes] = []
        self._chunk_indexes: list[bytes] = []
        self._attachment_indexes: list[bytes] = []
        self._metadata_indexes: list[bytes] = []
        self._counts: Counter = Counter()
        self._t_min: int | None = None
        self._t_max: int = 0
        self._started_sensors: set[str] = set()
        self._tf_written = False
        self._closed = False

        self._write(MAGIC)
        self._write(_rec(_OP_HEADER, _s(PROFILE) + _s(LIBRARY)))
        rig_text = rig_to_toml(rig)
        now = time.time_ns()
        offset = self._f.tell()
        att_body = (
            struct.pack("<QQ", 0, now)
            + _s(RIG_ATTACHMENT)
            + _s("application/toml")
            + struct.pack("<Q", len(rig_text.encode()))
            + rig_text.encode()
        )
        crc = zlib.crc32(att_body)
        att = _rec(_OP_ATTACHMENT, att_body + struct.pack("<I", crc))
        self._write(att)
        self._attachment_indexes.append(
            _rec(
                _OP_ATTACHMENT_INDEX,
                struct.pack("<QQQQQ", offset, len(att), 0, now, len(rig_text.encode()))
                + _s(RIG_ATTACHMENT)
                + _s("application/toml"),
            )
        )
        meta = {
            "format": "teleview-recording",
            "format_version": "1",
            "rig_name": rig.name,
            "rig_toml": rig_text,
        }
        meta.update(metadata or {})
        offset = self._f.tell()
        rec = _rec(_OP_METADATA, _s("teleview") + _map(meta))
        self._write(rec)
        self._metadata_indexes.append(
            _rec(_OP_METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + _s("teleview"))
        )
        # every channel the rig implies, up front and outside chunks, so any later chunk decodes on its own
        for cam in rig.cameras:
            if image_format == "h264":
                self._channel(video_topic(cam), "foxglove.CompressedVideo", cam, "camera")
            else:
                self._channel(image_topic(cam), "foxglove.CompressedImage", cam, "camera")
            self._channel(calibration_topic(cam), "foxglove.CameraCalibration", cam, "calibration")
        for lid in rig.lidars:
            self._channel(points_topic(lid), "foxglove.PointCloud", lid, "lidar")
        self._channel(TF_TOPIC, "foxglove.FrameTransforms", ROOT_FRAME, "transforms")
        self._f.flush()

    # internals
    def _write(self, data: bytes) -> None:
        self._f.write(data)
        self.stats.bytes_written += len(data)

    def _schema(self, name: str) -> int:
        if name not in self._schemas:
            sid = len(self._schemas) + 1
            rec = _rec(
                _OP_SCHEMA,
                struct.pack("<H", sid) + _s(name) + _s("protobuf") + _bytes(_descriptor_set(self._pb[name])),
            )
            self._write(rec)
            self._schema_records.append(rec)
            self._schemas[name] = sid
        return self._schemas[name]

    def _channel(self, topic: str, schema: str, sensor: str, kind: str) -> int:
        if topic not in self._channels:
            sid = self._schema(schema)
            cid = len(self._channels) + 1
            body = (
                struct.pack("<HH", cid, sid)
                + _s(topic)
                + _s("protobuf")
                + _map({_META_SENSOR: sensor, _META_KIND: kind})
            )
            rec = _rec(_OP_CHANNEL, body)
            self._write(rec)
            self._channel_records.append(rec)
            self._channels[topic] = cid
        return self._channels[topic]

    def _message(self, channel_id: int, t_ns: int, seq: int, data: bytes, compress: bool = True) -> None:
        """One message as its own chunk, followed by its message index, flushed to the OS."""
        msg = _rec(_OP_MESSAGE, struct.pack("<HIQQ", channel_id, seq & 0xFFFFFFFF, t_ns, t_ns) + data)
        compression = self.compression if compress else ""
        if compression == "zstd":
            import zstandard

            payload = zstandard.ZstdCompressor(level=1).compress(
                msg
            )  # level 1: ~8x faster than 3 on scans, as small
        elif compression == "lz4":
            import lz4.frame

            payload = lz4.frame.compress(msg)
        else:
            payload = msg
        chunk_body = (
            struct.pack("<QQQI", t_ns, t_ns, len(msg), zlib.crc32(msg))
            + _s(compression)
            + struct.pack("<Q", len(payload))
            + payload
        )
        chunk_offset = self._f.tell()
        chunk = _rec(_OP_CHUNK, chunk_body)
        self._write(chunk)
        index_offset = self._f.tell()
        index = _rec(_OP_MESSAGE_INDEX, struct.pack("<HI", channel_id, 16) + struct.pack("<QQ", t_ns, 0))
        self._write(index)
        self._chunk_indexes.append(
            _rec(
                _OP_CHUNK_INDEX,
                struct.pack("<QQQQ", t_ns, t_ns, chunk_offset, len(chunk))
                + struct.pack("<I", 10)
                + struct.pack("<HQ", channel_id, index_offset)
                + struct.pack("<Q", len(index))
                + _s(compression)
                + struct.pack("<QQ", len(payload), len(msg)),
            )
        )
        self._counts[channel_id] += 1
        self._t_min = t_ns if self._t_min is None else min(self._t_min, t_ns)
        self._t_max = max(self._t_max, t_ns)
        self._f.flush()
        if self.fsync:
            os.fsync(self._f.fileno())

    def _write_transforms(self, t_ns: int) -> None:
        from scipy.spatial.transform import Rotation

        msg = self._pb["foxglove.FrameTransforms"]()
        poses = [(n, s.rig_from_camera) for n, s in self.rig.cameras.items()]
        poses += [(n, s.rig_from_lidar) for n, s in self.rig.lidars.items()]
        for name, rig_from_sensor in poses:
            tf = msg.transforms.add()
            _stamp(tf.timestamp, t_ns)
            tf.parent_frame_id, tf.child_frame_id = (
                ROOT_FRAME,
                name,
            )  # pose of child in parent: parent_from_child
            tf.translation.x, tf.translation.y, tf.translation.z = (float(v) for v in rig_from_sensor[:3, 3])
            qx, qy, qz, qw = Rotation.from_matrix(rig_from_sensor[:3, :3]).as_quat()
            tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w = (
                float(qx),
                float(qy),
                float(qz),
                float(qw),
            )
        self._message(self._channels[TF_TOPIC], t_ns, 0, msg.SerializeToString())

    def _write_calibration(self, camera: str, t_ns: int) -> None:
        cam = self.rig.camera(camera)
        msg = self._pb["foxglove.CameraCalibration"]()
        _stamp(msg.timestamp, t_ns)
        msg.frame_id = camera
        msg.width, msg.height = cam.width, cam.height
        d = list(cam.dist)
        if cam.model == "fisheye":
            msg.distortion_model = "kannala_brandt"
        elif len(d) > 5:
            msg.distortion_model = "rational_polynomial"
            d = (d + [0.0] * 8)[:8]
        else:
            msg.distortion_model = "plumb_bob"
            d = (d + [0.0] * 5)[:5]
        msg.D.extend(float(v) for v in d)
        msg.K.extend(float(v) for v in cam.K.ravel())
        msg.R.extend([1.0, 0, 0, 0, 1.0, 0, 0, 0, 1.0])
        p = np.zeros((3, 4))
        p[:, :3] = cam.K
        msg.P.extend(float(v) for v in p.ravel())
        cid = self._channel(calibration_topic(camera), "foxglove.CameraCalibration", camera, "calibration")
        self._message(cid, t_ns, 0, msg.SerializeToString())

    def _encode_image(self, frame: Frame) -> bytes:
        import cv2

        bgr = cv2.cvtColor(frame.image, cv2.COLOR_RGB2BGR)
        if self.image_format == "jpeg":
            ok, buf = cv2.imencode(".jpg", bgr, [cv2.IMWRITE_JPEG_QUALITY, self.jpeg_quality])
        else:
            ok, buf = cv2.imencode(".png", bgr, [cv2.IMWRITE_PNG_COMPRESSION, 1])
        if not ok:  # pragma: no cover - OpenCV encodes any uint8 RGB image
            raise McapError(f"{self.path}: could not encode frame {frame.seq} of camera {frame.camera!r}")
        return buf.tobytes()

    def _write_video(self, frame: Frame) -> None:
        """Encode one frame into its camera's H.264 stream and write the access units that come out."""
        img = frame.image
        h, w = img.shape[:2]
        pw, ph = video_size(w, h)
        if (pw, ph) != (
            w,
            h,
        ):  # 4:2:0 needs even sizes, the encoder's fast path widths of 8: repeat the edges
            img = np.pad(img, ((0, ph - h), (0, pw - w), (0, 0)), mode="edge")
        size = (img.shape[1], img.shape[0])
        have = self._encoders.get(frame.camera)
        if have is None or have[0] != size:
            if have is not None:  # a new size: a new stream, starting with a key frame and its parameter sets
                self._flush_video(frame.camera, have[1], close=True)
            spec = self.rig.cameras.get(frame.camera)
            fps = spec.rate_hz if spec is not None else 25.0
            try:
                encoder = self._video_encoder(size[0], size[1], fps)
            except Exception as exc:  # noqa: BLE001 - the encoder's own error names what is missing
                raise McapError(
                    f"{self.path}: cannot start the H.264 encoder of {frame.camera!r}: {exc}"
                ) from exc
            self._encoders[frame.camera] = (size, encoder)
            have = (size, encoder)
            # the stream's image size before padding, ahead of its first message (replay crops to it)
            meta = {
                "camera": frame.camera,
                "start_ns": str(frame.capture_ns),
                "width": str(w),
                "height": str(h),
            }
            offset = self._f.tell()
            rec = _rec(_OP_METADATA, _s(VIDEO_METADATA) + _map(meta))
            self._write(rec)
            self._metadata_indexes.append(
                _rec(_OP_METADATA_INDEX, struct.pack("<QQ", offset, len(rec)) + _s(VIDEO_METADATA))
            )
        self._video_seqs.setdefault(frame.camera, []).append(frame.seq)
        self._write_units(frame.camera, have[1].encode(np.ascontiguousarray(img), frame.capture_ns))

    def _write_units(self, camera: str, units) -> None:
        cid = self._channel(video_topic(camera), "foxglove.CompressedVideo", camera, "camera")
        seqs = self._video_seqs.get(camera, [])
        for unit in units:
            t = int(unit.capture_ns)
            msg = self._pb["foxglove.CompressedVideo"]()
            _stamp(msg.timestamp, t)
            msg.frame_id = camera
            msg.format = "h264"
            msg.data = bytes(unit.data)
            self._message(cid, t, seqs.pop(0) if seqs else 0, msg.SerializeToString(), compress=False)

    def _flush_video(self, camera: str, encoder, close: bool) -> None:
        pull = getattr(encoder, "pull", None)
        if callable(pull):
            self._write_units(camera, pull(0.5) if self._video_seqs.get(camera) else [])
        if close:
            encoder.close()

    def _encode_scan(self, scan: Scan) -> bytes:
        return point_cloud_bytes(scan)

    # public
    def write(self, sample: Sample) -> None:
        """Append one frame or scan (its capture time becomes the message's log time)."""
        if self._closed:
            raise McapError(f"{self.path}: writer is closed")
        t = int(sample.capture_ns)
        if t < 0:
            raise McapError(
                f"{self.path}: {type(sample).__name__} {sample.seq} of {sample.sensor!r} has capture time {t} ns; "
                "MCAP log times are unsigned (rig clock must start at or after 0)"
            )
        if not self._tf_written:
            self._write_transforms(t)
            self._tf_written = True
        if isinstance(sample, Frame) and self.image_format == "h264":
            if sample.camera not in self._started_sensors and sample.camera in self.rig.cameras:
                self._write_calibration(sample.camera, t)
            self._started_sensors.add(sample.camera)
            self._write_video(sample)
            self.stats.samples[sample.sensor] += 1
            self.stats.first_ns = t if self.stats.first_ns is None else min(self.stats.first_ns, t)
            self.stats.last_ns = t if self.stats.last_ns is None else max(self.stats.last_ns, t)
            return
        if isinstance(sample, Frame):
            if sample.camera not in self._started_sensors and sample.camera in self.rig.cameras:
                self._write_calibration(sample.camera, t)
            cid = self._channel(
                image_topic(sample.camera), "foxglove.CompressedImage", sample.camera, "camera"
            )
            msg = self._pb["foxglove.CompressedImage"]()
            _stamp(msg.timestamp, t)
            msg.frame_id = sample.camera
            msg.format = self.image_format
            msg.data = self._encode_image(sample)
            data = msg.SerializeToString()
        elif isinstance(sample, Scan):
            cid = self._channel(points_topic(sample.lidar), "foxglove.PointCloud", sample.lidar, "lidar")
            data = self._encode_scan(sample)
        else:
            raise McapError(f"{self.path}: can only record Frame or Scan, got {type(sample).__name__}")
        self._started_sensors.add(sample.sensor)
        # JPEG/PNG are compressed already: only scans (and the small records) go through the chunk compressor
        self._message(cid, t, sample.seq, data, compress=isinstance(sample, Scan))
        self.stats.samples[sample.sensor] += 1
        self.stats.first_ns = t if self.stats.first_ns is None else min(self.stats.first_ns, t)
        self.stats.last_ns = t if self.stats.last_ns is None else max(self.stats.last_ns, t)

    def close(self) -> RecordStats:
        """Write the summary (schemas, channels, statistics, indexes) and the footer; close the file."""
        if self._closed:
            return self.stats
        self._closed = True
        for camera, (_size, encoder) in list(self._encoders.items()):
            self._flush_video(camera, encoder, close=True)
        self._encoders.clear()
        self._write(_rec(_OP_DATA_END, struct.pack("<I", 0)))
        summary_start = self._f.tell()
        groups: list[tuple[int, bytes]] = []
        stats_body = struct.pack(
            "<QHIIIIQQ",
            sum(self._counts.values()),
            len(self._schemas),
            len(self._channels),
            len(self._attachment_indexes),
            len(self._metadata_indexes),
            len(self._chunk_indexes),
            self._t_min or 0,
            self._t_max,
        )
        counts = b"".join(struct.pack("<HQ", cid, n) for cid, n in sorted(self._counts.items()))
        stats_body += struct.pack("<I", len(counts)) + counts
        groups.append((_OP_SCHEMA, b"".join(self._schema_records)))
        groups.append((_OP_CHANNEL, b"".join(self._channel_records)))
        groups.append((_OP_STATISTICS, _rec(_OP_STATISTICS, stats_body)))
        groups.append((_OP_CHUNK_INDEX, b"".join(self._chunk_indexes)))
        groups.append((_OP_ATTACHMENT_INDEX, b"".join(self._attachment_indexes)))
        groups.append((_OP_METADATA_INDEX, b"".join(self._metadata_indexes)))
        summary = io.BytesIO()
        offsets = io.BytesIO()
        for opcode, data in groups:
            if not data:
                continue
            offsets.write(
                _rec(
                    _OP_SUMMARY_OFFSET, struct.pack("<BQQ", opcode, summary_start + summary.tell(), len(data))
                )
            )
            summary.write(data)
        summary_offset_start = summary_start + summary.tell()
        summary_bytes = summary.getvalue() + offsets.getvalue()
        footer_head = struct.pack("<BQQQ", _OP_FOOTER, 20, summary_start, summary_offset_start)
        crc = zlib.crc32(footer_head, zlib.crc32(summary_bytes))
        self._write(summary_bytes)
        self._write(footer_head + struct.pack("<I", crc))
        self._write(MAGIC)
        self._f.close()
        if self._partial is not None:
            os.replace(self._partial, self.path)
            self._partial = None
        return self.stats

    def __enter__(self) -> McapWriter:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


def record(
    source: Source,
    path: str | Path,
    *,
    max_samples: int | None = None,
    duration_s: float | None = None,
    on_sample: Callable[[Sample, RecordStats], None] | None = None,
    should_stop: Callable[[], bool] | None = None,
    read_timeout_s: float = 1.0,
    queue_depth: int = 4,
    **writer_options,
) -> RecordStats:
    """Record ``source`` to ``path`` until it ends, ``max_samples`` samples (frames and scans together), or
    ``duration_s`` of capture time after the first sample. ``on_sample`` is called after each write (progress,
    from the writing thread); ``should_stop`` is polled (for Ctrl-C handling by the caller).

    With ``queue_depth > 0`` a writer thread encodes and writes while the source produces the next samples (JPEG
    encoding and zstd release the GIL), holding at most ``queue_depth`` samples not yet on disk; 0 writes in the
    calling thread. Returns the statistics."""
    import queue
    import threading

    start = time.perf_counter()
    with McapWriter(path, source.rig, **writer_options) as writer:
        failure: list[BaseException] = []

        def write(sample: Sample) -> None:
            writer.write(sample)
            if on_sample is not None:
                on_sample(sample, writer.stats)

        pending: queue.Queue | None = queue.Queue(maxsize=queue_depth) if queue_depth > 0 else None
        worker = None
        if pending is not None:

            def drain() -> None:
                while True:
                    item = pending.get()
                    if item is None:
                        return
                    if not failure:
                        try:
                            write(item)
                        except BaseException as exc:  # noqa: BLE001 - handed to the caller's thread
                            failure.append(exc)

            worker = threading.Thread(target=drain, name="mcap-writer", daemon=True)
            worker.start()
        try:
            for sample in source.samples(
                max_samples=max_samples,
                duration_s=duration_s,
                should_stop=should_stop,
                read_timeout_s=read_timeout_s,
            ):
                if pending is None:
                    write(sample)
                else:
                    pending.put(sample)
                if failure:
                    break
        finally:
            if pending is not None:
                pending.put(None)
                worker.join()
        if failure:
            raise failure[0]
    stats = writer.stats
    stats.wall_s = time.perf_counter() - start
    stats.dropped = int(getattr(source, "dropped", 0) or 0)
    return stats


# -- reading ---------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class Damage:
    """A part of the file that could not be used: its byte offset, the topic when known, and why."""

    offset: int
    topic: str | None
    reason: str

    def __str__(self) -> str:
        where = f" (topic {self.topic})" if self.topic else ""
        return f"offset {self.offset}{where}: {self.reason}"


@dataclass
class McapReport:
    """What a reader found: samples delivered per topic, damaged parts, and whether the file was complete."""

    path: Path
    delivered: Counter = field(default_factory=Counter)
    damaged: list[Damage] = field(default_factory=list)
    #: True when the file ends with a valid footer and magic (the writer closed it)
    complete: bool = False
    #: byte offset where an incomplete final record starts (a recording cut off by a crash), else None
    truncated_at: int | None = None
    #: bytes skipped while searching for the next intact record after a damaged one
    skipped_bytes: int = 0
    #: messages on channels the reader does not turn into samples (calibration, transforms, foreign topics)
    other_messages: int = 0
    #: samples that arrived more than the reorder window late (delivered out of capture-time order)
    late: int = 0

    @property
    def recovered(self) -> int:
        return sum(self.delivered.values())

    def summary(self) -> str:
        state = "complete" if self.complete else "incomplete (no footer)"
        if self.truncated_at is not None:
            state += f", cut off at byte {self.truncated_at}"
        text = f"{self.path}: {state}; {self.recovered} samples read"
        if self.damaged:
            text += f"; {len(self.damaged)} damaged part(s) skipped: " + "; ".join(
                str(d) for d in self.damaged[:5]
            )
        return text


@dataclass
class _Channel:
    id: int
    topic: str
    encoding: str
    schema_id: int
    metadata: dict


class McapSource(Source):
    """Replays an MCAP recording as a Source, in capture-time (log-time) order.

    The rig comes from the file's ``rig.toml`` attachment (or metadata) unless ``rig`` is given. ``realtime=True``
    paces delivery to capture time (``speed`` times real time). Reading tolerates a missing summary and footer,
    damaged chunks and messages (see :attr:`report`); a file that is not MCAP at all raises :class:`McapError`.
    Samples are delivered through a reorder buffer of ``reorder_window`` messages, so a file written out of time
    order (other writers) still comes out in order; teleview's own files are written in order.
    ``on_damage`` is called with each :class:`Damage` as it is found (for a warning in a live display).
    ``video_decoder()`` makes a decoder per camera for H.264 recordings (an object whose ``decode(data)`` returns the
    RGB image of one access unit, or ``None`` before the first key frame; :mod:`teleview.sources.video` builds one on
    GStreamer, and ``teleview.sources.open_source`` passes it). A decoded image is cropped to the size the
    ``teleview.video`` metadata record before its stream names (else the rig camera's size), when it is that
    size's :func:`video_size`.
    """

    def __init__(
        self,
        path: str | Path,
        *,
        rig: Rig | None = None,
        realtime: bool = False,
        speed: float = 1.0,
        reorder_window: int = 64,
        on_damage: Callable[[Damage], None] | None = None,
        video_decoder: Callable | None = None,
    ) -> None:
        self.path = Path(path)
        if not self.path.is_file():
            raise McapError(f"{self.path}: no such MCAP file")
        self._video_decoder = video_decoder
        self._decoders: dict[str, object] = {}
        self._video_sizes: dict[str, list[tuple[int, int, int]]] = {}  # camera -> (start_ns, width, height)
        self.realtime, self.speed = realtime, float(speed)
        self.reorder_window = max(1, int(reorder_window))
        self.on_damage = on_damage
        self.report = McapReport(self.path)
        self._pb = _pb()
        self._fh = open(self.path, "rb")  # noqa: SIM115 - closed in close()
        size = os.fstat(self._fh.fileno()).st_size
        if size < len(MAGIC):
            self._fh.close()
            raise McapError(f"{self.path}: not an MCAP file ({size} bytes, shorter than the 8-byte magic)")
        self._mm = mmap.mmap(self._fh.fileno(), 0, access=mmap.ACCESS_READ)
        if self._mm[:8] != MAGIC:
            head = bytes(self._mm[:8])
            self.close()
            raise McapError(
                f"{self.path}: not an MCAP file (starts with {head!r}, expected the magic {MAGIC!r})"
            )
        self._size = size
        self._schemas: dict[int, tuple[str, str, bytes]] = {}
        self._channels: dict[int, _Channel] = {}
        self._rig_text: str | None = None
        self._metadata: dict[str, dict] = {}
        self._summary_stats: dict | None = None
        self._attachment_index: list[tuple[int, str]] = []  # (offset, name) from a complete file's summary
        self._read_summary()
        self._records = self._scan()
        # reorder buffer of (log_time, arrival order, file offset, channel id, sequence, payload)
        self._pending: list[tuple[int, int, int, int, int, bytes]] = []
        self._order = 0
        self._scan_done = False
        self._last_delivered_ns: int | None = None
        self._pacer = Pacer(self.speed)
        # read ahead until the first message so the rig (attachment near the start) is known
        self._fill(until_first_message=True)
        if rig is None and self._rig_text is None:
            self._rig_from_attachment_index()  # other writers may put the attachment after the messages
        if rig is None:
            if self._rig_text is None:
                self.close()
                raise McapError(
                    f"{self.path}: no {RIG_ATTACHMENT!r} attachment or 'teleview' metadata with the rig; "
                    "pass a rig (teleview ... --rig rig.toml)"
                )
            from teleview.rig.toml_io import rig_from_toml

            try:
                rig = rig_from_toml(self._rig_text, source=f"{self.path}:{RIG_ATTACHMENT}")
            except RigError:
                self.close()
                raise
            self.recorded_rig: Rig | None = rig
        else:
            self.recorded_rig = None
            if self._rig_text is not None:
                from teleview.rig.toml_io import rig_from_toml

                try:
                    self.recorded_rig = rig_from_toml(self._rig_text, source=f"{self.path}:{RIG_ATTACHMENT}")
                except RigError:
                    self.recorded_rig = None
        self.rig = rig
        video = sorted(
            ch.topic
            for ch in self._channels.values()
            if self._schemas.get(ch.schema_id, ("",))[0] == "foxglove.CompressedVideo"
        )
        if video and video_decoder is None:
            self.close()
            raise McapError(
                f"{self.path}: its cameras are H.264 video ({', '.join(video)}); open it with "
                "teleview.sources.open_source (or pass video_decoder=teleview.sources.video.h264_decoder)"
            )

    def rig_mismatch(self) -> list[str]:
        """How the rig in use differs from the rig stored in the recording (empty when they agree or when the
        file has no rig): sensors only one of them has, and cameras whose image size differs."""
        rec = self.recorded_rig
        if rec is None or rec is self.rig:
            return []
        out = []
        missing = [n for n in rec.sensor_names if n not in self.rig.sensor_names]
        extra = [n for n in self.rig.sensor_names if n not in rec.sensor_names]
        if missing:
            out.append(f"recorded sensors not in the rig: {', '.join(missing)}")
        if extra:
            out.append(f"rig sensors not in the recording: {', '.join(extra)}")
        for name, spec in self.rig.cameras.items():
            if name in rec.cameras:
                a, b = spec.model, rec.cameras[name].model
                if (a.width, a.height) != (b.width, b.height):
                    out.append(
                        f"camera {name} is {a.width}x{a.height} in the rig, {b.width}x{b.height} recorded"
                    )
        return out

    # -- summary (when the file is complete) ---------------------------------------------------------------------
    def _read_summary(self) -> None:
        mm, size = self._mm, self._size
        if size < 8 + 9 + 20 + 8 or mm[size - 8 : size] != MAGIC:
            return
        foot = size - 8 - 29
        if mm[foot] != _OP_FOOTER or struct.unpack_from("<Q", mm, foot + 1)[0] != 20:
            return
        summary_start, _offset_start, _crc = struct.unpack_from("<QQI", mm, foot + 9)
        self.report.complete = True
        if summary_start == 0 or summary_start >= foot:
            return
        pos = summary_start
        try:
            while pos < foot:
                op, length = struct.unpack_from("<BQ", mm, pos)
                body = _Cursor(mm, pos + 9, pos + 9 + length)
                if pos + 9 + length > foot:
                    break
                if op == _OP_SCHEMA:
                    self._parse_schema(body)
                elif op == _OP_CHANNEL:
                    self._parse_channel(body)
                elif op == _OP_STATISTICS:
                    n_msgs = body.u64()
                    body.take(2 + 4 * 5)
                    t0, t1 = body.u64(), body.u64()
                    self._summary_stats = {"message_count": n_msgs, "start_ns": t0, "end_ns": t1}
                elif op == _OP_ATTACHMENT_INDEX:
                    offset, _length = body.u64(), body.u64()
                    body.take(24)  # log time, create time, data size
                    self._attachment_index.append((offset, body.string()))
                pos += 9 + length
        except (McapError, struct.error, UnicodeDecodeError):
            pass  # a damaged summary: the front-to-back scan still finds everything

    def _rig_from_attachment_index(self) -> None:
        for offset, name in self._attachment_index:
            if name != RIG_ATTACHMENT or offset + 9 > self._size or self._mm[offset] != _OP_ATTACHMENT:
                continue
            length = struct.unpack_from("<Q", self._mm, offset + 1)[0]
            if offset + 9 + length <= self._size:
                try:
                    self._parse_attachment(offset, _Cursor(self._mm, offset + 9, offset + 9 + length), length)
                except (McapError, struct.error, UnicodeDecodeError) as exc:
                    self._damage(offset, None, f"attachment {name!r} does not parse: {exc}")
            return

    def _parse_schema(self, c: _Cursor) -> None:
        sid = c.u16()
        name, enc, data = c.string(), c.string(), c.data32()
        self._schemas.setdefault(sid, (name, enc, data))

    def _parse_channel(self, c: _Cursor) -> None:
        cid, sid = c.u16(), c.u16()
        topic, enc, meta = c.string(), c.string(), c.strmap()
        self._channels.setdefault(cid, _Channel(cid, topic, enc, sid, meta))

    # -- front-to-back scan, tolerant of damage ------------------------------------------------------------------
    def _damage(self, offset: int, topic: str | None, reason: str) -> None:
        d = Damage(offset, topic, reason)
        self.report.damaged.append(d)
        if self.on_damage is not None:
            self.on_damage(d)

    def _chunk_topics(self, after: int) -> str | None:
        """Topics named by the message-index records right after a chunk (they survive a damaged chunk body)."""
        topics, pos = [], after
        while pos + 9 <= self._size and self._mm[pos] == _OP_MESSAGE_INDEX:
            length = struct.unpack_from("<Q", self._mm, pos + 1)[0]
            if length < 6 or pos + 9 + length > self._size:
                break
            cid = struct.unpack_from("<H", self._mm, pos + 9)[0]
            ch = self._channels.get(cid)
            topics.append(ch.topic if ch else f"channel {cid}")
            pos += 9 + length
        return ", ".join(topics) or None

    def _chunk_records(self, offset: int, length: int):
        """Decompress and CRC-check a chunk; yield (offset_in_file_or_chunk, opcode, cursor) of inner records."""
        c = _Cursor(self._mm, offset + 9, offset + 9 + length)
        _t0, _t1, usize, crc = c.u64(), c.u64(), c.u64(), c.u32()
        compression = c.string()
        payload = c.data64()
        if compression == "zstd":
            import zstandard

            data = zstandard.ZstdDecompressor().decompress(payload, max_output_size=usize)
        elif compression == "lz4":
            import lz4.frame

            data = lz4.frame.decompress(payload)
        elif compression == "":
            data = payload
        else:
            raise McapError(f"unsupported chunk compression {compression!r}")
        if len(data) != usize:
            raise McapError(f"chunk decompressed to {len(data)} bytes, its header says {usize}")
        if crc != 0 and zlib.crc32(data) != crc:
            raise McapError(f"chunk CRC mismatch (stored {crc:#010x}, computed {zlib.crc32(data):#010x})")
        pos = 0
        while pos < len(data):
            if pos + 9 > len(data):
                raise McapError(f"record inside chunk at {pos} is cut off")
            op, rlen = struct.unpack_from("<BQ", data, pos)
            if pos + 9 + rlen > len(data):
                raise McapError(f"record inside chunk at {pos} runs past the chunk end")
            yield pos, op, _Cursor(data, pos + 9, pos + 9 + rlen)
            pos += 9 + rlen

    def _resync(self, start: int) -> int | None:
        """The offset of the next intact chunk after ``start`` (found by its framing and CRC), or None."""
        mm, pos = self._mm, start
        while True:
            pos = mm.find(bytes([_OP_CHUNK]), pos, self._size)
            if pos < 0 or pos + 9 + 40 > self._size:
                return None
            length = struct.unpack_from("<Q", mm, pos + 1)[0]
            if 40 <= length < _MAX_RECORD and pos + 9 + length <= self._size:
                try:
                    for _ in self._chunk_records(pos, length):
                        pass
                    return pos
                except Exception:  # noqa: BLE001 - not a chunk start; keep searching
                    pass
            pos += 1

    def _scan(self):
        """Yield ('message', offset, cursor) for every message found; handles other records on the way."""
        mm, size, pos = self._mm, self._size, 8
        while pos < size:
            if pos + 9 > size:
                self.report.truncated_at = pos
                return
            op, length = struct.unpack_from("<BQ", mm, pos)
            end = pos + 9 + length
            if op == 0 or op > _OP_DATA_END or length >= _MAX_RECORD or end > size:
                nxt = self._resync(pos + 1)
                if nxt is None and end > size and 0 < op <= _OP_DATA_END and not self.report.complete:
                    # the usual crash: the last record was being written when the process died
                    self.report.truncated_at = pos
                    return
                reason = f"record with opcode {op:#04x} and length {length} cannot be framed"
                if nxt is None:
                    self._damage(pos, None, reason + f"; no intact chunk after it ({size - pos} bytes lost)")
                    self.report.skipped_bytes += size - pos
                    return
                self._damage(pos, None, reason + f"; resumed at the next intact chunk, offset {nxt}")
                self.report.skipped_bytes += nxt - pos
                pos = nxt
                continue
            body = _Cursor(mm, pos + 9, end)
            try:
                if op == _OP_CHUNK:
                    try:
                        inner = list(self._chunk_records(pos, length))
                    except Exception as exc:  # noqa: BLE001 - zstd/lz4/CRC errors all mean a damaged chunk
                        self._damage(pos, self._chunk_topics(end), f"damaged chunk skipped: {exc}")
                        pos = end
                        continue
                    for ipos, iop, icur in inner:
                        if iop == _OP_SCHEMA:
                            self._parse_schema(icur)
                        elif iop == _OP_CHANNEL:
                            self._parse_channel(icur)
                        elif iop == _OP_MESSAGE:
                            yield pos, ipos, icur
                elif op == _OP_MESSAGE:
                    yield pos, None, body
                elif op == _OP_SCHEMA:
                    self._parse_schema(body)
                elif op == _OP_CHANNEL:
                    self._parse_channel(body)
                elif op == _OP_ATTACHMENT:
                    self._parse_attachment(pos, body, length)
                elif op == _OP_METADATA:
                    name, meta = body.string(), body.strmap()
                    self._metadata[name] = meta
                    if name == "teleview" and self._rig_text is None and "rig_toml" in meta:
                        self._rig_text = meta["rig_toml"]
                    if name == VIDEO_METADATA:
                        try:
                            entry = (int(meta["start_ns"]), int(meta["width"]), int(meta["height"]))
                        except (KeyError, ValueError):
                            self._damage(
                                pos, None, f"metadata {name!r} lacks start_ns, width or height; ignored"
                            )
                        else:
                            self._video_sizes.setdefault(meta.get("camera", ""), []).append(entry)
                elif op in (_OP_DATA_END, _OP_FOOTER):
                    return
            except (McapError, struct.error, UnicodeDecodeError) as exc:
                self._damage(pos, None, f"record with opcode {op:#04x} does not parse: {exc}")
            pos = end

    def _parse_attachment(self, pos: int, c: _Cursor, length: int) -> None:
        start = c.pos
        _log, _create = c.u64(), c.u64()
        name, _media = c.string(), c.string()
        data = c.data64()
        crc = c.u32()
        if crc != 0:
            computed = zlib.crc32(bytes(self._mm[start : c.pos - 4]))
            if computed != crc:
                self._damage(pos, None, f"attachment {name!r} fails its CRC; ignored")
                return
        if name == RIG_ATTACHMENT:
            try:
                self._rig_text = data.decode("utf-8")
            except UnicodeDecodeError:
                self._damage(pos, None, f"attachment {name!r} is not UTF-8 text; ignored")

    def _fill(self, until_first_message: bool = False) -> None:
        """Read records until the reorder buffer holds ``reorder_window`` messages (or the file ends)."""
        while not self._scan_done and (len(self._pending) < self.reorder_window):
            try:
                chunk_pos, inner_pos, cur = next(self._records)
            except StopIteration:
                self._scan_done = True
                break
            offset = chunk_pos  # a message inside a chunk is reported at its chunk's offset
            try:
                cid, seq, log_time, _pub = cur.u16(), cur.u32(), cur.u64(), cur.u64()
                data = cur.take(cur.end - cur.pos)
            except McapError as exc:
                self._damage(offset, None, f"message does not parse: {exc}")
                continue
            self._order += 1
            heapq.heappush(self._pending, (log_time, self._order, offset, cid, seq, data))
            if until_first_message:
                break

    # -- decoding ------------------------------------------------------------------------------------------------------
    def _decode(self, offset: int, cid: int, seq: int, log_time: int, data: bytes) -> Sample | None:
        ch = self._channels.get(cid)
        if ch is None:
            self._damage(offset, None, f"message on unknown channel {cid} (its channel record is missing)")
            return None
        schema = self._schemas.get(ch.schema_id, ("", "", b""))[0]
        sensor = ch.metadata.get(_META_SENSOR) or ch.topic.strip("/").split("/")[0]
        try:
            if schema == "foxglove.CompressedImage" and ch.encoding == "protobuf":
                return self._decode_image(data, sensor, seq, log_time)
            if schema == "foxglove.CompressedVideo" and ch.encoding == "protobuf":
                return self._decode_video(data, sensor, seq, log_time, offset, ch.topic)
            if schema == "foxglove.PointCloud" and ch.encoding == "protobuf":
                return self._decode_scan(data, sensor, seq, log_time)
        except Exception as exc:  # noqa: BLE001 - protobuf, OpenCV and shape errors all mean a bad message
            self._damage(offset, ch.topic, f"message {seq} does not decode as {schema}: {exc}")
            return None
        self.report.other_messages += 1
        return None

    def _decode_image(self, data: bytes, camera: str, seq: int, t: int) -> Frame:
        import cv2

        msg = self._pb["foxglove.CompressedImage"]()
        msg.ParseFromString(data)
        buf = np.frombuffer(msg.data, np.uint8)
        rgb_flag = getattr(cv2, "IMREAD_COLOR_RGB", None)  # OpenCV >= 4.10 decodes straight to RGB
        img = cv2.imdecode(buf, rgb_flag if rgb_flag is not None else cv2.IMREAD_COLOR) if buf.size else None
        if img is None:
            raise McapError(f"{msg.format or 'image'} data ({buf.size} bytes) does not decode")
        if rgb_flag is None:
            img = cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
        return Frame(img, camera, t, seq)

    def _decode_video(
        self, data: bytes, camera: str, seq: int, t: int, offset: int, topic: str
    ) -> Frame | None:
        msg = self._pb["foxglove.CompressedVideo"]()
        msg.ParseFromString(data)
        if msg.format != "h264":
            raise McapError(f"video format {msg.format!r}; teleview replays 'h264'")
        decoder = self._decoders.get(camera)
        if decoder is None:
            decoder = self._decoders[camera] = self._video_decoder()
        img = decoder.decode(msg.data)
        if img is None:  # before the stream's first key frame
            self._damage(offset, topic, f"message {seq}: H.264 before the first key frame; skipped")
            return None
        sizes = [(w, h) for start, w, h in self._video_sizes.get(camera, []) if start <= t]
        spec = self.rig.cameras.get(camera)
        if sizes:
            w, h = sizes[-1]
        elif spec is not None:
            w, h = spec.model.width, spec.model.height
        else:
            w, h = img.shape[1], img.shape[0]
        if (img.shape[1], img.shape[0]) == video_size(w, h) != (w, h):
            img = np.ascontiguousarray(img[:h, :w])
        return Frame(img, camera, t, seq)

    def _decode_scan(self, data: bytes, lidar: str, seq: int, t: int) -> Scan:
        return scan_from_point_cloud(data, lidar, seq, t)

    # -- Source --------------------------------------------------------------------------------------------------------
    def streams(self) -> list[StreamInfo]:
        out = super().streams()
        if self._summary_stats is not None:
            out = [
                StreamInfo(s.name, s.kind, s.rate_hz, {**s.extra, **{"file": str(self.path)}}) for s in out
            ]
        return out

    @property
    def metadata(self) -> dict[str, dict]:
        return dict(self._metadata)

    def read(self, timeout_s: float | None = None) -> Sample | None:
        while True:
            self._fill()
            if not self._pending:
                self.finished = True
                return None
            log_time, _order, offset, cid, seq, data = heapq.heappop(self._pending)
            sample = self._decode(offset, cid, seq, log_time, data)
            if sample is None:
                continue
            if self._last_delivered_ns is not None and log_time < self._last_delivered_ns:
                self.report.late += 1
            self._last_delivered_ns = max(log_time, self._last_delivered_ns or log_time)
            if self.realtime:
                self._pace(log_time)
            self.report.delivered[self._channels[cid].topic] += 1
            return sample

    def _pace(self, t_ns: int) -> None:
        self._pacer.wait(t_ns)

    def close(self) -> None:
        for decoder in getattr(self, "_decoders", {}).values():
            decoder.close()
        if hasattr(self, "_decoders"):
            self._decoders.clear()
        mm = getattr(self, "_mm", None)
        if mm is not None:
            try:
                mm.close()
            except BufferError:  # pragma: no cover - a live memoryview; the OS frees it at exit
                pass
            self._mm = None
        fh = getattr(self, "_fh", None)
        if fh is not None:
            fh.close()
            self._fh = None
        self.finished = True
