"""Lidar scans, the rig and per-frame metadata with their capture times, over Zenoh.

Why Zenoh: scans are large (64 x 1024 points, ~1.5 MB with per-point times) and irregular, which suits a pub/sub
engine better than an RTP payloader; Zenoh is peer-to-peer without a broker (a camera node listens, displays
connect), has a queryable for "the rig now" so a display started late still gets it, runs over TCP, QUIC or TLS
with credentials, and ships as one PyPI wheel (``eclipse-zenoh``). GStreamer would need a custom payloader per type.

Key expressions: ``teleview/<prefix>/scan/<lidar>``, ``teleview/<prefix>/frame/<camera>``, ``teleview/<prefix>/rig``.

Wire format of one message (all integers little-endian)::

    b"TVM1" | u32 header length H | H bytes of UTF-8 JSON header | array bytes
    header = {"kind": "scan"|"frame"|"rig", "sensor": str, "seq": int, "capture_ns": int,
              "arrays": [{"name", "dtype", "shape", "offset", "nbytes"}...], "extra": {...}}

Offsets are relative to the end of the header. Decoding validates every field and names the message and field
that is wrong (:class:`MetadataError`); a subscriber counts and drops bad messages, it never raises in a callback.
"""

from __future__ import annotations

import json
import logging
import queue
import struct
import threading
from dataclasses import dataclass, field

import numpy as np

from teleview.rig import Rig
from teleview.sensors import Scan

__all__ = [
    "MetadataError",
    "FrameMeta",
    "encode_scan",
    "decode",
    "encode_frame_meta",
    "encode_rig",
    "MetadataPublisher",
    "MetadataSubscriber",
    "zenoh_config",
    "Security",
    "endpoint",
]

log = logging.getLogger("teleview.transport.metadata")
MAGIC = b"TVM1"
_DTYPES = {"float32", "float64", "int64", "int32", "int16", "uint8", "uint16"}
_SCAN_ARRAYS = ("points", "intensity", "time_ns", "beam", "column")
MAX_HEADER = 1 << 16


class MetadataError(ValueError):
    """A metadata message is malformed (the message names the key and field)."""


@dataclass(frozen=True)
class FrameMeta:
    """What a camera node says about one frame: its seq and capture times (shared clock and source clock)."""

    camera: str
    seq: int
    capture_ns: int
    source_capture_ns: int
    extra: dict = field(default_factory=dict)


def _pack(
    kind: str, sensor: str, seq: int, capture_ns: int, arrays: dict[str, np.ndarray], extra=None
) -> bytes:
    specs, blobs, off = [], [], 0
    for name, a in arrays.items():
        a = np.ascontiguousarray(a)
        if a.dtype.name not in _DTYPES:
            raise MetadataError(f"array {name!r}: dtype {a.dtype} is not sendable ({sorted(_DTYPES)})")
        b = a.astype(a.dtype.newbyteorder("<"), copy=False).tobytes()
        specs.append(
            {"name": name, "dtype": a.dtype.name, "shape": list(a.shape), "offset": off, "nbytes": len(b)}
        )
        blobs.append(b)
        off += len(b)
    header = json.dumps(
        {
            "kind": kind,
            "sensor": sensor,
            "seq": int(seq),
            "capture_ns": int(capture_ns),
            "arrays": specs,
            "extra": extra or {},
        },
        separators=(",", ":"),
    ).encode()
    return MAGIC + struct.pack("<I", len(header)) + header + b"".join(blobs)


def encode_scan(scan: Scan, capture_shift_ns: int = 0) -> bytes:
    """A Scan as one message; ``capture_shift_ns`` moves it onto the shared clock (the camera node's offset)."""
    arrays = {
        "points": scan.points,
        "intensity": scan.intensity,
        "time_ns": scan.time_ns + np.int64(capture_shift_ns),
    }
    if scan.beam is not None:
        arrays["beam"] = scan.beam
    if scan.column is not None:
        arrays["column"] = scan.column
    return _pack("scan", scan.lidar, scan.seq, scan.capture_ns + capture_shift_ns, arrays)


def encode_frame_meta(meta: FrameMeta) -> bytes:
    return _pack(
        "frame",
        meta.camera,
        meta.seq,
        meta.capture_ns,
        {},
        {"source_capture_ns": int(meta.source_capture_ns), **meta.extra},
    )


def encode_rig(rig: Rig) -> bytes:
    from teleview.rig.toml_io import rig_to_toml

    return _pack("rig", rig.name, 0, 0, {"toml": np.frombuffer(rig_to_toml(rig).encode(), np.uint8)})


def decode(payload: bytes, where: str = "message"):
    """A Scan, FrameMeta or Rig from one message; MetadataError naming ``where`` and the field when malformed."""
    p = memoryview(bytes(payload))
    if len(p) < 8 or bytes(p[:4]) != MAGIC:
        raise MetadataError(
            f"{where}: not a teleview metadata message (expected magic {MAGIC!r}, "
            f"got {bytes(p[:4])!r}, {len(p)} bytes)"
        )
    (hl,) = struct.unpack("<I", p[4:8])
    if hl > MAX_HEADER or 8 + hl > len(p):
        raise MetadataError(f"{where}: header length {hl} exceeds the message ({len(p)} bytes): truncated?")
    try:
        h = json.loads(bytes(p[8 : 8 + hl]).decode())
    except (UnicodeDecodeError, json.JSONDecodeError) as exc:
        raise MetadataError(f"{where}: header is not JSON: {exc}") from None
    for f, t in (("kind", str), ("sensor", str), ("seq", int), ("capture_ns", int), ("arrays", list)):
        if not isinstance(h.get(f), t):
            raise MetadataError(f"{where}: header field {f!r} must be {t.__name__}, got {h.get(f)!r}")
    body = p[8 + hl :]
    arrays = {}
    for i, s in enumerate(h["arrays"]):
        w = f"{where}: array {i} ({s.get('name') if isinstance(s, dict) else s!r})"
        if not isinstance(s, dict) or s.get("dtype") not in _DTYPES or not isinstance(s.get("shape"), list):
            raise MetadataError(f"{w}: needs name, dtype in {sorted(_DTYPES)}, shape")
        dt = np.dtype(s["dtype"]).newbyteorder("<")
        n = int(np.prod(s["shape"])) * dt.itemsize
        off, nb = s.get("offset"), s.get("nbytes")
        if nb != n or not isinstance(off, int) or off < 0 or off + n > len(body):
            raise MetadataError(
                f"{w}: {nb} bytes at offset {off} do not fit shape {s['shape']} {s['dtype']} "
                f"in a body of {len(body)} bytes (truncated?)"
            )
        arrays[s["name"]] = (
            np.frombuffer(body[off : off + n], dt).reshape(s["shape"]).astype(dt.newbyteorder("="))
        )
    kind = h["kind"]
    try:
        if kind == "scan":
            if "points" not in arrays:
                raise MetadataError(f"{where}: scan without 'points'")
            return Scan(
                arrays["points"],
                h["sensor"],
                h["capture_ns"],
                h["seq"],
                **{k: arrays[k] for k in _SCAN_ARRAYS[1:] if k in arrays},
            )
        if kind == "frame":
            extra = dict(h.get("extra") or {})
            src = extra.pop("source_capture_ns", h["capture_ns"])
            return FrameMeta(h["sensor"], h["seq"], h["capture_ns"], int(src), extra)
        if kind == "rig":
            from teleview.rig.toml_io import rig_from_toml

            return rig_from_toml(arrays["toml"].tobytes().decode(), f"{where} (rig)")
    except (ValueError, KeyError) as exc:
        if isinstance(exc, MetadataError):
            raise
        raise MetadataError(f"{where}: {kind} message does not hold a valid {kind}: {exc}") from None
    raise MetadataError(f"{where}: unknown kind {kind!r}; expected 'scan', 'frame' or 'rig'")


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
            query.reply(f"{self.prefix}/rig", self._rig_bytes)

    def _put(self, key: str, payload: bytes) -> None:
        pub = self._pubs.get(key)
        if pub is None:
            import zenoh

            # scans and metadata are few and matter: wait for buffer space rather than drop (Zenoh's put default)
            pub = self._pubs[key] = self.session.declare_publisher(
                key, congestion_control=zenoh.CongestionControl.BLOCK
            )
        pub.put(payload)
        self.sent += 1

    def publish_scan(self, scan: Scan, capture_shift_ns: int = 0) -> None:
        self._put(f"{self.prefix}/scan/{scan.lidar}", encode_scan(scan, capture_shift_ns))

    def publish_frame(self, meta: FrameMeta) -> None:
        self._put(f"{self.prefix}/frame/{meta.camera}", encode_frame_meta(meta))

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
            msg = decode(sample.payload.to_bytes(), key)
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
                msg = decode(reply.ok.payload.to_bytes(), f"{self.prefix}/rig")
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
