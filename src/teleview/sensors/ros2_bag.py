"""ROS 2 bags (a bag folder with metadata.yaml, or a single .db3 or .mcap file) as a Source, read with ``rosbags``.

What becomes what:

============================  ==============================================================================
message type                  teleview
============================  ==============================================================================
``sensor_msgs/Image``         a camera named by the message's ``frame_id``; encodings rgb8, bgr8, rgba8, bgra8,
                              mono8, mono16 (top 8 bits), bayer_*8; ``Frame`` (H, W, 3) uint8 RGB
``sensor_msgs/CompressedImage`` the same, JPEG or PNG (a camera with both keeps the raw ``Image`` topic)
``sensor_msgs/CameraInfo``    the camera's intrinsics and distortion (matched by ``frame_id``, else by the topic's
                              namespace); ``plumb_bob``/``rational_polynomial`` give the pinhole model, ``equidistant``
                              the fisheye model. A camera without one gets nominal intrinsics (60 degrees across)
``sensor_msgs/PointCloud2``   a lidar named by its ``frame_id``; x, y, z, ``intensity``, ``ring`` (beam) and per-point
                              time from ``t`` (ns after the stamp), ``time`` (s after the stamp) or ``timestamp``
                              (absolute s or ns, or s after the stamp); points that are not finite are dropped
``tf2_msgs/TFMessage`` on     the rig's extrinsics: each sensor's pose in the root of the static transform tree
``/tf_static``                (``base_link`` when the tree has it), chained from parent to child
============================  ==============================================================================

ROS's optical frames (x right, y down, z forward) are teleview's camera frame and ROS's body frames (x forward,
y left, z up) its lidar and rig frames (REP 103), so poses are taken as they are. Capture time is the header stamp
(the bag's log time where the stamp is zero), in ns. Samples come out in capture-time order through a reorder
buffer of ``reorder_window`` messages. A message that cannot be decoded is dropped and counted
(:attr:`Ros2BagSource.report`); the source goes on.
"""

from __future__ import annotations

import heapq
import math
import re
from collections import Counter
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from teleview.errors import UserError
from teleview.geometry import CameraModel
from teleview.rig import CameraSpec, LidarSpec, Rig, RigError
from teleview.rig.model import MAX_LIDAR_BEAMS, MAX_LIDAR_COLUMNS, MAX_RATE_HZ

from .source import Pacer, Sample, Source
from .types import Frame, Scan

__all__ = ["Ros2BagSource", "Ros2BagError", "Ros2BagReport", "image_from_ros", "scan_arrays_from_ros"]

IMAGE = "sensor_msgs/msg/Image"
COMPRESSED = "sensor_msgs/msg/CompressedImage"
CLOUD = "sensor_msgs/msg/PointCloud2"
INFO = "sensor_msgs/msg/CameraInfo"
TF = "tf2_msgs/msg/TFMessage"
STATIC_TOPIC = "/tf_static"

# sensor_msgs/PointField datatypes
_POINT_TYPES = {1: "i1", 2: "u1", 3: "i2", 4: "u2", 5: "i4", 6: "u4", 7: "f4", 8: "f8"}
_FISHEYE = ("equidistant", "fisheye", "kannala_brandt")
_PINHOLE = ("plumb_bob", "rational_polynomial", "")


class Ros2BagError(UserError, ValueError):
    """A ROS 2 bag cannot be opened or holds nothing teleview can use (the message names the bag)."""


@dataclass
class Ros2BagReport:
    """What the reader found: samples per topic, dropped messages with the reason, topics it does not use."""

    path: Path
    delivered: Counter = field(default_factory=Counter)
    dropped: Counter = field(default_factory=Counter)
    reasons: dict[str, str] = field(default_factory=dict)
    ignored_topics: list[str] = field(default_factory=list)
    notes: list[str] = field(default_factory=list)

    def drop(self, topic: str, reason: str) -> None:
        self.dropped[topic] += 1
        self.reasons.setdefault(topic, reason)

    def summary(self) -> str:
        text = f"{self.path}: {sum(self.delivered.values())} samples read"
        if self.dropped:
            text += "; dropped: " + "; ".join(
                f"{n} on {t} ({self.reasons[t]})" for t, n in sorted(self.dropped.items())
            )
        if self.ignored_topics:
            text += "; not used: " + ", ".join(self.ignored_topics)
        for note in self.notes:
            text += f"; {note}"
        return text


def _stamp_ns(header) -> int:
    return int(header.stamp.sec) * 1_000_000_000 + int(header.stamp.nanosec)


def _name(frame_id: str, topic: str) -> str:
    text = frame_id.strip().strip("/") or topic.strip("/").split("/")[0]
    return re.sub(r"[^A-Za-z0-9_.-]+", "_", text) or "sensor"


def _namespace(topic: str) -> str:
    return topic.rsplit("/", 1)[0]


def image_from_ros(msg) -> np.ndarray:
    """(H, W, 3) uint8 RGB from a ``sensor_msgs/Image`` or ``sensor_msgs/CompressedImage``; ``ValueError`` says
    why not."""
    import cv2

    if hasattr(msg, "format"):  # CompressedImage
        buf = np.asarray(msg.data, np.uint8)
        if "compresseddepth" in msg.format.lower().replace(" ", ""):
            raise ValueError(f"compressed depth ({msg.format!r}) is not a camera image")
        img = cv2.imdecode(buf, cv2.IMREAD_COLOR) if buf.size else None
        if img is None:
            raise ValueError(f"{msg.format or 'image'} data ({buf.size} bytes) does not decode")
        return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)
    enc = msg.encoding.lower()
    h, w, step = int(msg.height), int(msg.width), int(msg.step)
    channels = {"rgb8": 3, "bgr8": 3, "8uc3": 3, "rgba8": 4, "bgra8": 4, "mono8": 1, "8uc1": 1}
    wide = {"mono16": 1, "16uc1": 1}
    if enc in channels:
        depth, n = np.uint8, channels[enc]
    elif enc in wide:
        depth, n = np.dtype(">u2" if msg.is_bigendian else "<u2"), 1
    elif enc.startswith("bayer_") and enc.endswith("8"):
        depth, n = np.uint8, 1
    else:
        raise ValueError(f"image encoding {msg.encoding!r} is not one teleview reads")
    item = np.dtype(depth).itemsize
    data = np.asarray(msg.data, np.uint8)
    if h <= 0 or w <= 0 or step < w * n * item or data.size < step * h:
        raise ValueError(f"{w}x{h} {msg.encoding} with step {step} does not fit {data.size} data bytes")
    rows = data[: step * h].reshape(h, step)[:, : w * n * item]
    img = np.ascontiguousarray(rows).view(depth).reshape(h, w, n) if n > 1 else rows.view(depth).reshape(h, w)
    if enc in wide:
        return cv2.cvtColor((img >> 8).astype(np.uint8), cv2.COLOR_GRAY2RGB)
    if enc.startswith("bayer_"):
        code = {
            "rggb": cv2.COLOR_BayerBG2RGB,  # OpenCV names Bayer patterns by the second row's first two pixels
            "bggr": cv2.COLOR_BayerRG2RGB,
            "gbrg": cv2.COLOR_BayerGR2RGB,
            "grbg": cv2.COLOR_BayerGB2RGB,
        }.get(enc[6:10])
        if code is None:
            raise ValueError(f"image encoding {msg.encoding!r} is not one teleview reads")
        return cv2.cvtColor(np.ascontiguousarray(img), code)
    if n == 1:
        return cv2.cvtColor(np.ascontiguousarray(img), cv2.COLOR_GRAY2RGB)
    if enc in ("bgr8", "8uc3"):
        return np.ascontiguousarray(img[:, :, ::-1])
    if enc == "bgra8":
        return np.ascontiguousarray(img[:, :, 2::-1])
    return np.ascontiguousarray(img[:, :, :3])


def scan_arrays_from_ros(msg) -> dict[str, np.ndarray | None]:
    """A ``sensor_msgs/PointCloud2`` as arrays: ``points`` (N, 3), ``intensity``, ``beam``, ``time_ns`` (absolute,
    from the header stamp), ``None`` where the cloud lacks the field. Non-finite points are dropped."""
    fields = {}
    for f in msg.fields:
        if f.datatype not in _POINT_TYPES:
            raise ValueError(f"field {f.name!r} has unknown datatype {f.datatype}")
        fields[f.name] = ((">" if msg.is_bigendian else "<") + _POINT_TYPES[f.datatype], int(f.offset))
    if not {"x", "y", "z"} <= set(fields):
        raise ValueError(f"point cloud lacks x, y, z fields (has {sorted(fields)})")
    step, width, height = int(msg.point_step), int(msg.width), int(msg.height)
    row_step = int(msg.row_step) or step * width
    data = np.asarray(msg.data, np.uint8)
    if step <= 0 or row_step < step * width or data.size < row_step * height:
        raise ValueError(f"{width}x{height} points of {step} bytes do not fit {data.size} data bytes")
    for name, (fmt, off) in fields.items():
        if off + np.dtype(fmt).itemsize > step:
            raise ValueError(f"field {name!r} at offset {off} runs past the {step}-byte point")
    rows = data[: row_step * height].reshape(height, row_step)[:, : step * width]
    dtype = np.dtype(
        {
            "names": list(fields),
            "formats": [f for f, _ in fields.values()],
            "offsets": [o for _, o in fields.values()],
            "itemsize": step,
        }
    )
    arr = np.ascontiguousarray(rows).reshape(-1).view(dtype)
    pts = np.stack([arr["x"], arr["y"], arr["z"]], axis=1).astype(np.float64)
    keep = np.all(np.isfinite(pts), axis=1)
    arr, pts = arr[keep], pts[keep].astype(np.float32)
    stamp = _stamp_ns(msg.header)
    time_ns = None
    if "t" in fields:
        time_ns = stamp + arr["t"].astype(np.int64)
    elif "time" in fields:
        time_ns = stamp + np.rint(arr["time"].astype(np.float64) * 1e9).astype(np.int64)
    elif "timestamp" in fields:
        ts = arr["timestamp"].astype(np.float64)
        if ts.size and np.nanmax(ts) > 1e15:
            time_ns = np.rint(ts).astype(np.int64)
        elif ts.size and np.nanmax(ts) > 1e8:
            time_ns = np.rint(ts * 1e9).astype(np.int64)
        else:
            time_ns = stamp + np.rint(ts * 1e9).astype(np.int64)
    return {
        "points": pts,
        "intensity": arr["intensity"].astype(np.float32) if "intensity" in fields else None,
        "beam": arr["ring"].astype(np.int16) if "ring" in fields else None,
        "time_ns": time_ns,
    }


def _quat_matrix(q) -> np.ndarray:
    x, y, z, w = float(q.x), float(q.y), float(q.z), float(q.w)
    n = math.sqrt(x * x + y * y + z * z + w * w)
    if not n > 0:
        raise ValueError("zero quaternion")
    from scipy.spatial.transform import Rotation

    return Rotation.from_quat([x / n, y / n, z / n, w / n]).as_matrix()


def _nominal_camera(name: str, width: int, height: int, hfov_deg: float = 60.0) -> CameraModel:
    f = (width / 2) / math.tan(math.radians(hfov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    return CameraModel(name, width, height, K)


def _camera_from_info(name: str, info, size: tuple[int, int]) -> CameraModel | None:
    """The camera model a CameraInfo message gives, or None when it says the camera is uncalibrated."""
    K = np.asarray(info.k, np.float64).reshape(3, 3)
    if not K[0, 0] > 0:
        return None
    d = np.asarray(info.d, np.float64)
    model = info.distortion_model.strip().lower()
    if model in _FISHEYE:
        return CameraModel(name, *size, K, dist=(list(d) + [0.0] * 4)[:4], model="fisheye")
    if model not in _PINHOLE:
        raise RigError(
            f"camera {name!r}: distortion model {info.distortion_model!r} is not one teleview reads"
        )
    while d.size and d.size not in (4, 5, 8, 12) and d[-1] == 0:
        d = d[:-1]
    if d.size not in (0, 4, 5, 8, 12):
        d = np.concatenate([d, np.zeros(max(0, 8 - d.size))])[:8] if d.size < 8 else d[:12]
    return CameraModel(name, *size, K, dist=d)


class Ros2BagSource(Source):
    """Frames and scans of a ROS 2 bag (module docstring) in capture-time order; ``rig`` replaces the rig built
    from the bag; ``realtime=True`` paces delivery to capture time (``speed`` times real time)."""

    def __init__(
        self,
        path: str | Path,
        *,
        rig: Rig | None = None,
        realtime: bool = False,
        speed: float = 1.0,
        reorder_window: int = 64,
    ) -> None:
        self.path = Path(path)
        self.realtime, self.speed = bool(realtime), float(speed)
        self.reorder_window = max(1, int(reorder_window))
        self.report = Ros2BagReport(self.path)
        self._reader = self._open()
        try:
            self._plan()
            built = self._build_rig()
        except BaseException:
            self.close()
            raise
        self.calibrated = all(self._calibrated.values()) if rig is None else True
        self.recorded_rig = built
        self.rig = rig if rig is not None else built
        self._messages = None
        self._exhausted = False
        self._pending: list = []
        self._order = 0
        self._seq: Counter = Counter()
        self._pacer = Pacer(self.speed)

    # -- opening -----------------------------------------------------------------------------------------------
    def _open(self):
        from rosbags.highlevel import AnyReader, AnyReaderError
        from rosbags.typesys import Stores, get_typestore

        p = self.path
        if not p.exists():
            raise Ros2BagError(f"{p}: no such ROS 2 bag (expected a bag folder, a .db3 or a .mcap file)")
        if p.is_file() and p.suffix.lower() not in (".db3", ".mcap"):
            raise Ros2BagError(f"{p}: not a ROS 2 bag (expected a bag folder, a .db3 or a .mcap file)")
        if p.is_dir() and not (p / "metadata.yaml").is_file():
            raise Ros2BagError(
                f"{p}: a folder without metadata.yaml; give the bag folder or its .db3/.mcap file"
            )
        try:
            reader = AnyReader([p], default_typestore=get_typestore(Stores.ROS2_HUMBLE))
            reader.open()
        except (AnyReaderError, OSError, ValueError, KeyError) as exc:
            raise Ros2BagError(f"{p}: cannot read it as a ROS 2 bag: {exc}") from None
        except Exception as exc:  # noqa: BLE001 - rosbags' storage errors (sqlite, mcap) have no common base
            raise Ros2BagError(f"{p}: cannot read it as a ROS 2 bag: {type(exc).__name__}: {exc}") from None
        return reader

    def _first(self, conn):
        """The first message of a connection, deserialized, or None."""
        gen = self._reader.messages(connections=[conn])
        try:
            for c, _t, raw in gen:
                try:
                    return self._reader.deserialize(raw, c.msgtype)
                except Exception as exc:  # noqa: BLE001 - any decoding error means a bad message
                    self.report.drop(c.topic, f"does not deserialize: {exc}")
                    return None
        finally:
            gen.close()
        return None

    def _plan(self) -> None:
        """Which topics become which sensors, with the first message of each (for sizes and frame ids)."""
        conns = self._reader.connections
        images = [c for c in conns if c.msgtype == IMAGE] + [c for c in conns if c.msgtype == COMPRESSED]
        clouds = [c for c in conns if c.msgtype == CLOUD]
        infos = [c for c in conns if c.msgtype == INFO]
        static = [c for c in conns if c.msgtype == TF and c.topic == STATIC_TOPIC]
        used = set()
        self._sensor_of: dict[int, tuple[str, str]] = {}  # connection id -> (kind, sensor name)
        self._first_msgs: dict[str, object] = {}
        self._topic_of: dict[str, str] = {}
        taken: set[str] = set()
        for conn in images + clouds:
            msg = self._first(conn)
            if msg is None:
                continue
            kind = "lidar" if conn.msgtype == CLOUD else "camera"
            name = _name(msg.header.frame_id, conn.topic)
            if kind == "camera" and name in taken and self._kind(name) == "camera":
                continue  # a second topic of the same camera (compressed beside raw)
            if name in taken:
                name = f"{name}_{kind}"
            taken.add(name)
            self._sensor_of[id(conn)] = (kind, name)
            self._first_msgs[name] = msg
            self._topic_of[name] = conn.topic
            used.add(id(conn))
        self._infos = {}
        for conn in infos:
            msg = self._first(conn)
            if msg is not None:
                self._infos[conn.topic] = msg
            used.add(id(conn))
        self._static: list = []
        for conn in static:
            gen = self._reader.messages(connections=[conn])
            for c, _t, raw in gen:
                try:
                    self._static.extend(self._reader.deserialize(raw, c.msgtype).transforms)
                except Exception as exc:  # noqa: BLE001
                    self.report.drop(c.topic, f"does not deserialize: {exc}")
            used.add(id(conn))
        self._conns = [c for c in images + clouds if id(c) in self._sensor_of]
        self.report.ignored_topics = sorted({c.topic for c in conns if id(c) not in used})
        if not self._conns:
            types = sorted({f"{c.topic} ({c.msgtype})" for c in conns}) or ["no topics"]
            raise Ros2BagError(
                f"{self.path}: no camera or lidar topics (sensor_msgs Image, CompressedImage or PointCloud2); "
                f"it has {', '.join(types)}"
            )

    def _kind(self, name: str) -> str:
        for kind, n in self._sensor_of.values():
            if n == name:
                return kind
        return ""

    # -- the rig -----------------------------------------------------------------------------------------------
    def _poses(self, frames: dict[str, str]) -> dict[str, np.ndarray]:
        """root_from_sensor of each sensor (sensor name -> its frame id) through the static transform tree."""
        parent: dict[str, tuple[str, np.ndarray]] = {}
        for tf in self._static:
            t = np.eye(4)
            try:
                t[:3, :3] = _quat_matrix(tf.transform.rotation)
            except ValueError:
                self.report.notes.append(
                    f"static transform {tf.header.frame_id} -> {tf.child_frame_id}: zero quaternion"
                )
                continue
            tr = tf.transform.translation
            t[:3, 3] = [tr.x, tr.y, tr.z]
            parent[tf.child_frame_id.strip("/")] = (tf.header.frame_id.strip("/"), t)

        def chain(frame: str) -> tuple[str, np.ndarray]:
            t, seen = np.eye(4), set()
            while frame in parent and frame not in seen:
                seen.add(frame)
                up, parent_from_frame = parent[frame]
                t = parent_from_frame @ t
                frame = up
            return frame, t

        def pose_in(root: str, frame: str) -> np.ndarray | None:
            # root_from_frame when root is frame itself or one of its ancestors
            t, cur, seen = np.eye(4), frame, set()
            while cur != root:
                if cur not in parent or cur in seen:
                    return None
                seen.add(cur)
                up, parent_from_cur = parent[cur]
                t = parent_from_cur @ t
                cur = up
            return t

        ids = {name: fid.strip("/") for name, fid in frames.items()}
        all_frames = set(parent) | {p for p, _ in parent.values()}
        root = "base_link" if "base_link" in all_frames else None
        if root is None:
            tops = [chain(f)[0] for f in ids.values() if f in parent]
            root = Counter(tops).most_common(1)[0][0] if tops else None
        out = {}
        for name, fid in ids.items():
            t = pose_in(root, fid) if root is not None else None
            if t is None:
                if root is not None:
                    self.report.notes.append(
                        f"{name}: frame {fid!r} is not under {root!r} in /tf_static; placed at the rig origin"
                    )
                t = np.eye(4)
            out[name] = t
        if root is None:
            self.report.notes.append("no /tf_static: every sensor placed at the rig origin")
        self.root_frame = root
        return out

    def _rate(self, name: str) -> float:
        topic = self._topic_of[name]
        info = self._reader.topics.get(topic)
        n = int(info.msgcount) if info is not None else 0
        span = self._reader.duration / 1e9
        if n > 1 and span > 0:
            return float(min(MAX_RATE_HZ, max(1e-3, (n - 1) / span)))
        return 10.0

    def _build_rig(self) -> Rig:
        frames = {name: msg.header.frame_id for name, msg in self._first_msgs.items()}
        poses = self._poses(frames)
        cameras, lidars = {}, {}
        self._calibrated: dict[str, bool] = {}
        for name, msg in self._first_msgs.items():
            kind = self._kind(name)
            if kind == "camera":
                try:
                    img = image_from_ros(msg)
                except ValueError as exc:
                    raise Ros2BagError(
                        f"{self.path}: topic {self._topic_of[name]}: first image: {exc}"
                    ) from None
                size = (img.shape[1], img.shape[0])
                info = self._info_for(name, msg.header.frame_id)
                model = None
                if info is not None:
                    if (int(info.width), int(info.height)) not in (size, (0, 0)):
                        self.report.notes.append(
                            f"{name}: camera_info is {info.width}x{info.height}, the images {size[0]}x{size[1]}"
                        )
                    try:
                        model = _camera_from_info(name, info, size)
                    except (RigError, ValueError) as exc:
                        raise Ros2BagError(f"{self.path}: camera_info of {name!r}: {exc}") from None
                self._calibrated[name] = model is not None
                if model is None:
                    model = _nominal_camera(name, *size)
                    self.report.notes.append(f"{name}: no calibrated camera_info; nominal intrinsics")
                try:
                    cameras[name] = CameraSpec(model.with_pose(poses[name]), rate_hz=self._rate(name))
                except (RigError, ValueError) as exc:
                    raise Ros2BagError(f"{self.path}: camera {name!r}: {exc}") from None
            else:
                beams = columns = None
                try:
                    arrays = scan_arrays_from_ros(msg)
                    if arrays["beam"] is not None and arrays["beam"].size:
                        beams = int(arrays["beam"].max()) + 1
                except ValueError:
                    pass
                if int(msg.height) > 1:
                    columns = int(msg.width)
                beams = beams if beams is not None and 0 < beams <= MAX_LIDAR_BEAMS else None
                columns = columns if columns is not None and 0 < columns <= MAX_LIDAR_COLUMNS else None
                try:
                    lidars[name] = LidarSpec(
                        name, poses[name], rate_hz=self._rate(name), beams=beams, columns=columns
                    )
                except (RigError, ValueError) as exc:
                    raise Ros2BagError(f"{self.path}: lidar {name!r}: {exc}") from None
        return Rig(name=self.path.stem or "ros2", cameras=cameras, lidars=lidars)

    def _info_for(self, name: str, frame_id: str):
        for info in self._infos.values():
            if info.header.frame_id == frame_id:
                return info
        ns = _namespace(self._topic_of[name])
        for topic, info in self._infos.items():
            if _namespace(topic) == ns:
                return info
        return None

    # -- reading -----------------------------------------------------------------------------------------------
    def _decode(self, conn, log_ns: int, raw: bytes) -> Sample | None:
        kind, name = self._sensor_of[id(conn)]
        try:
            msg = self._reader.deserialize(raw, conn.msgtype)
            t = _stamp_ns(msg.header) or int(log_ns)
            seq = self._seq[name]
            if kind == "camera":
                sample = Frame(image_from_ros(msg), name, t, seq)
            else:
                a = scan_arrays_from_ros(msg)
                sample = Scan(
                    a["points"], name, t, seq, intensity=a["intensity"], time_ns=a["time_ns"], beam=a["beam"]
                )
        except Exception as exc:  # noqa: BLE001 - any decoding error drops this message only
            self.report.drop(conn.topic, str(exc) or type(exc).__name__)
            return None
        self._seq[name] += 1
        return sample

    def read(self, timeout_s: float | None = None) -> Sample | None:
        if self._reader is None:
            self.finished = True
            return None
        if self._messages is None and not self._exhausted:
            self._messages = self._reader.messages(connections=self._conns)
        while len(self._pending) < self.reorder_window and not self._exhausted:
            try:
                conn, log_ns, raw = next(self._messages)
            except StopIteration:
                self._exhausted = True
                break
            except Exception as exc:  # noqa: BLE001 - a damaged bag: keep what was read
                self.report.notes.append(f"reading stopped: {exc}")
                self._exhausted = True
                break
            sample = self._decode(conn, log_ns, raw)
            if sample is not None:
                self._order += 1
                heapq.heappush(self._pending, (sample.capture_ns, self._order, conn.topic, sample))
        if not self._pending:
            self.finished = True
            return None
        t, _o, topic, sample = heapq.heappop(self._pending)
        if self.realtime:
            self._pace(t)
        self.report.delivered[topic] += 1
        return sample

    def _pace(self, t_ns: int) -> None:
        self._pacer.wait(t_ns)

    def rig_mismatch(self) -> list[str]:
        rec = self.recorded_rig
        if rec is None or rec is self.rig:
            return []
        out = []
        missing = [n for n in rec.sensor_names if n not in self.rig.sensor_names]
        if missing:
            out.append(f"bag sensors not in the rig: {', '.join(missing)}")
        return out

    def close(self) -> None:
        reader = getattr(self, "_reader", None)
        if reader is not None:
            try:
                reader.close()
            except Exception:  # noqa: BLE001 - closing twice or after a failed open
                pass
            self._reader = None
        self.finished = True
