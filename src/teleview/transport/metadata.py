"""Lidar scans, the rig and per-frame metadata with their capture times, over Zenoh.

Why Zenoh: scans are large (64 x 1024 points, ~1.5 MB with per-point times) and irregular, which suits a pub/sub
engine better than an RTP payloader; Zenoh is peer-to-peer without a broker (a camera node listens, displays
connect), has a queryable for "the rig now" so a display started late still gets it, runs over TCP, QUIC or TLS
with credentials, and ships as one PyPI wheel (``eclipse-zenoh``). GStreamer would need a custom payloader per type.

Key expressions and encodings (each sample carries its Zenoh encoding, so any Zenoh tool can read them)::

    teleview/<prefix>/scan/<lidar>     application/protobuf;foxglove.PointCloud   one lidar scan (Foxglove schema)
    teleview/<prefix>/frame/<camera>   application/json                          one frame's seq and capture times
    teleview/<prefix>/rig              text/plain;teleview.rig.toml              the rig (a queryable: ask for it)

A scan is a ``foxglove.PointCloud`` (protobuf, the schema Foxglove and its SDKs publish): frame id = the lidar,
timestamp = the sweep's capture time on the shared clock, fields x, y, z, intensity (float32), time_offset_ns
(float64, each point's time after the timestamp), beam and column (int16) when the lidar has them; the scan's seq
rides in the sample's attachment as JSON ``{"seq": N}`` (0 when absent). A frame is JSON ``{"camera", "seq",
"capture_ns", "source_capture_ns", ...}`` (integers; more keys are the camera node's extras). The rig is teleview's
rig TOML (docs/rig-format.md). Decoding validates every field and names the key and field that is wrong
(:class:`MetadataError`); a subscriber counts and drops bad messages, it never raises in a callback.
"""

from __future__ import annotations

import json
import logging
import queue
import threading
from dataclasses import dataclass, field

from teleview.errors import UserError
from teleview.rig import Rig
from teleview.sensors import Scan

__all__ = [
    "MetadataError",
    "FrameMeta",
    "encode_scan",
    "decode",
    "encode_frame_meta",
    "encode_rig",
    "SCAN_ENCODING",
    "FRAME_ENCODING",
    "RIG_ENCODING",
    "MetadataPublisher",
    "MetadataSubscriber",
    "zenoh_config",
    "Security",
    "endpoint",
]

log = logging.getLogger("teleview.transport.metadata")


class MetadataError(UserError, ValueError):
    """A metadata message is malformed (the message names the key and field)."""


@dataclass(frozen=True)
class FrameMeta:
    """What a camera node says about one frame: its seq and capture times (shared clock and source clock)."""

    camera: str
    seq: int
    capture_ns: int
    source_capture_ns: int
    extra: dict = field(default_factory=dict)


#: the Zenoh encoding of each kind of message
SCAN_ENCODING = "application/protobuf;foxglove.PointCloud"
FRAME_ENCODING = "application/json"
RIG_ENCODING = "text/plain;teleview.rig.toml"
_FRAME_INTS = ("seq", "capture_ns", "source_capture_ns")


def encode_scan(scan: Scan, capture_shift_ns: int = 0) -> tuple[bytes, bytes]:
    """(payload, attachment) of a Scan: a ``foxglove.PointCloud`` and its seq; ``capture_shift_ns`` moves it onto
    the shared clock (the camera node's offset)."""
    from teleview.sensors.mcap_io import point_cloud_bytes

    payload = point_cloud_bytes(scan, scan.capture_ns + int(capture_shift_ns))
    return payload, json.dumps({"seq": int(scan.seq)}).encode()


def encode_frame_meta(meta: FrameMeta) -> bytes:
    extra = {k: v for k, v in meta.extra.items() if k not in ("camera", *_FRAME_INTS)}
    return json.dumps(
        {
            "camera": meta.camera,
            "seq": int(meta.seq),
            "capture_ns": int(meta.capture_ns),
            "source_capture_ns": int(meta.source_capture_ns),
            **extra,
        }
    ).encode()


def encode_rig(rig: Rig) -> bytes:
    from teleview.rig.toml_io import rig_to_toml

    return rig_to_toml(rig).encode()


def _kind(key: str) -> tuple[str, str]:
    """('scan' | 'frame' | 'rig', sensor) from a teleview key expression."""
    parts = key.split("/")
    if len(parts) >= 3 and parts[0] == "teleview" and parts[-1] == "rig":
        return "rig", ""
    if len(parts) >= 4 and parts[0] == "teleview" and parts[-2] in ("scan", "frame") and parts[-1]:
        return parts[-2], parts[-1]
    raise MetadataError(
        f"{key}: not a teleview metadata key (expected teleview/<prefix>/scan/<lidar>, .../frame/<camera> "
        "or .../rig)"
    )


def decode(key: str, payload: bytes, attachment: bytes | None = None):
    """A Scan, FrameMeta or Rig from one sample on ``key`` (its kind is the key's); MetadataError naming the key
    and the field when malformed."""
    from teleview.sensors.mcap_io import McapError, scan_from_point_cloud

    kind, sensor = _kind(key)
    data = bytes(payload)
    if kind == "scan":
        seq = 0
        if attachment:
            try:
                seq = json.loads(bytes(attachment).decode()).get("seq", 0)
            except (UnicodeDecodeError, json.JSONDecodeError, AttributeError):
                raise MetadataError(f'{key}: attachment is not JSON {{"seq": N}}') from None
            if not isinstance(seq, int) or isinstance(seq, bool):
                raise MetadataError(f"{key}: attachment field 'seq' must be int, got {seq!r}")
        try:
            return scan_from_point_cloud(data, sensor, seq)
        except (McapError, ValueError) as exc:
            raise MetadataError(f"{key}: scan message: {exc}") from None
    if kind == "frame":
        try:
            h = json.loads(data.decode())
        except (UnicodeDecodeError, json.JSONDecodeError) as exc:
            raise MetadataError(f"{key}: frame message is not JSON: {exc}") from None
        if not isinstance(h, dict):
            raise MetadataError(f"{key}: frame message must be a JSON object, got {type(h).__name__}")
        for f in _FRAME_INTS[:2]:
            if not isinstance(h.get(f), int) or isinstance(h.get(f), bool):
                raise MetadataError(f"{key}: frame field {f!r} must be int, got {h.get(f)!r}")
        src = h.get("source_capture_ns", h["capture_ns"])
        if not isinstance(src, int) or isinstance(src, bool):
            raise MetadataError(f"{key}: frame field 'source_capture_ns' must be int, got {src!r}")
        extra = {k: v for k, v in h.items() if k not in ("camera", *_FRAME_INTS)}
        return FrameMeta(sensor, h["seq"], h["capture_ns"], src, extra)
    from teleview.rig.toml_io import rig_from_toml

    try:
        return rig_from_toml(data.decode(), f"{key} (rig)")
    except (UnicodeDecodeError, ValueError, KeyError) as exc:
        raise MetadataError(f"{key}: rig message does not hold a valid rig: {exc}") from None


@dataclass(frozen=True)
class Security:
    """TLS and credentials for the metadata links (all optional; paths to PEM files).

    Listener (camera node): ``tls_cert`` + ``tls_key`` and a ``dictionary_file`` of ``user:password`` lines.
    Connector (display): ``tls_root_ca`` (the CA that signed the listener's certificate, whose subject alternative
    names must include the address connected to) and ``user`` + ``password``. With TLS on, endpoints use ``tls/``.
    """

    tls_cert: str | None = None
    tls_key: str | None = None
    tls_root_ca: str | None = None
    user: str | None = None
    password: str | None = None
    dictionary_file: str | None = None

    @property
    def tls(self) -> bool:
        return bool(self.tls_cert or self.tls_root_ca)


def endpoint(address: str, port: int, security: Security | None = None) -> str:
    """'tcp/ADDR:PORT', or 'tls/ADDR:PORT' when ``security`` turns TLS on."""
    return f"{'tls' if security is not None and security.tls else 'tcp'}/{address}:{port}"


def zenoh_config(
    *, listen: list[str] | None = None, connect: list[str] | None = None, security: Security | None = None
):
    """A Zenoh peer config that opens only the sockets asked for: it listens on ``listen`` and nothing else (no
    list: no listener at all, where Zenoh's default would listen on every interface), connects to ``connect``
    ('tcp/ADDR:PORT' or 'tls/...'), and neither scouts by multicast nor connects to peers it hears of by gossip
    (deployments and tests address only what the topology names)."""
    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", json.dumps("peer"))
    conf.insert_json5("scouting/multicast/enabled", "false")
    conf.insert_json5("scouting/gossip/enabled", "false")
    conf.insert_json5("listen/endpoints", json.dumps(list(listen or [])))
    conf.insert_json5("connect/endpoints", json.dumps(list(connect or [])))
    sec = security or Security()
    keys = {
        "transport/link/tls/listen_certificate": sec.tls_cert,
        "transport/link/tls/listen_private_key": sec.tls_key,
        "transport/link/tls/root_ca_certificate": sec.tls_root_ca,
        "transport/auth/usrpwd/user": sec.user,
        "transport/auth/usrpwd/password": sec.password,
        "transport/auth/usrpwd/dictionary_file": sec.dictionary_file,
    }
    for k, v in keys.items():
        if v is not None:
            conf.insert_json5(k, json.dumps(str(v)))
    return conf


class MetadataPublisher:
    """A camera node's side: publish scans and per-frame metadata, answer queries for the rig."""

    def __init__(
        self,
        prefix: str,
        *,
        listen: list[str] | None = None,
        connect: list[str] | None = None,
        rig: Rig | None = None,
        security: Security | None = None,
    ):
        import zenoh

        self.prefix = f"teleview/{prefix}"
        self.session = zenoh.open(zenoh_config(listen=listen, connect=connect, security=security))
        self._pubs: dict[str, object] = {}
        self._rig_bytes = encode_rig(rig) if rig is not None and rig.cameras else None
        self._queryable = self.session.declare_queryable(f"{self.prefix}/rig", self._on_rig_query)
        self.sent = 0

    def _on_rig_query(self, query) -> None:
        if self._rig_bytes is not None:
            import zenoh

            query.reply(f"{self.prefix}/rig", self._rig_bytes, encoding=zenoh.Encoding(RIG_ENCODING))

    def _put(self, key: str, payload: bytes, encoding: str, attachment: bytes | None = None) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            import zenoh

            # scans and metadata are few and matter: wait for buffer space rather than drop (Zenoh's put default)
            pub = self._pubs[key] = self.session.declare_publisher(
                key, encoding=zenoh.Encoding(encoding), congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(payload, attachment=attachment)
        self.sent += 1

    def publish_scan(self, scan: Scan, capture_shift_ns: int = 0) -> None:
        payload, attachment = encode_scan(scan, capture_shift_ns)
        self._put(f"{self.prefix}/scan/{scan.lidar}", payload, SCAN_ENCODING, attachment)

    def publish_frame(self, meta: FrameMeta) -> None:
        self._put(f"{self.prefix}/frame/{meta.camera}", encode_frame_meta(meta), FRAME_ENCODING)

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # noqa: BLE001 - closing twice
            pass


class MetadataSubscriber:
    """A display's side: scans into a queue, frame metadata into a table (capture_ns -> FrameMeta), the rig on
    request. Malformed messages are counted in ``bad`` and logged, never raised."""

    def __init__(
        self,
        prefix: str,
        *,
        connect: list[str] | None = None,
        listen: list[str] | None = None,
        max_scans: int = 32,
        keep_frames: int = 2048,
        security: Security | None = None,
    ):
        import zenoh

        self.prefix = f"teleview/{prefix}"
        self.endpoints = list(connect or [])
        self.session = zenoh.open(zenoh_config(listen=listen, connect=connect, security=security))
        self.scans: queue.Queue = queue.Queue(maxsize=max_scans)
        self._frames: dict[tuple[str, int], FrameMeta] = {}
        self._order: list[tuple[str, int]] = []
        self._keep = keep_frames
        self._lock = threading.Lock()
        self.bad = 0
        self.received = 0
        self.scans_dropped = 0
        self._sub = self.session.declare_subscriber(f"{self.prefix}/**", self._on_sample)

    def _on_sample(self, sample) -> None:
        key = str(sample.key_expr)
        try:
            att = sample.attachment
            msg = decode(key, sample.payload.to_bytes(), None if att is None else att.to_bytes())
        except MetadataError as exc:
            self.bad += 1
            log.warning("%s", exc)
            return
        self.received += 1
        if isinstance(msg, Scan):
            while True:
                try:
                    self.scans.put_nowait(msg)
                    break
                except queue.Full:
                    try:
                        self.scans.get_nowait()
                        self.scans_dropped += 1
                    except queue.Empty:
                        pass
        elif isinstance(msg, FrameMeta):
            k = (msg.camera, msg.capture_ns)
            with self._lock:
                self._frames[k] = msg
                self._order.append(k)
                if len(self._order) > self._keep:
                    self._frames.pop(self._order.pop(0), None)

    def connected(self) -> bool:
        """True once at least one peer (a camera node) is connected."""
        return any(True for _ in self.session.info.peers_zid())

    def wait_connected(self, timeout_s: float = 5.0) -> bool:
        """Wait for a peer; log a warning naming the endpoints when none connects (refused: wrong certificate
        authority or credentials, or nothing listening)."""
        import time

        t_end = time.monotonic() + timeout_s
        while time.monotonic() < t_end:
            if self.connected():
                return True
            time.sleep(0.05)
        log.warning(
            "metadata: no camera node connected at %s after %.1f s (refused? check the TLS root CA, user "
            "and password)",
            ", ".join(self.endpoints) or "(no endpoint)",
            timeout_s,
        )
        return False

    def frame_meta(self, camera: str, capture_ns: int) -> FrameMeta | None:
        with self._lock:
            return self._frames.get((camera, capture_ns))

    def rig(self, timeout_s: float = 2.0) -> Rig | None:
        """Ask the camera nodes for the rig (None when none answers in time)."""
        for reply in self.session.get(f"{self.prefix}/rig", timeout=timeout_s):
            try:
                msg = decode(f"{self.prefix}/rig", reply.ok.payload.to_bytes())
            except (MetadataError, AttributeError) as exc:
                self.bad += 1
                log.warning("rig reply: %s", exc)
                continue
            if isinstance(msg, Rig):
                return msg
        return None

    def close(self) -> None:
        try:
            self.session.close()
        except Exception:  # noqa: BLE001
            pass
