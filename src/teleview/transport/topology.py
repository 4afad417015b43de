"""Topology files (TOML): hosts, codecs, nodes and the streams between them. Validated before anything starts.

```toml
[topology]
name = "one-machine"

[hosts.site]                      # one table per machine (or network namespace)
address = "127.0.0.1"             # where the other hosts reach it; its nodes listen on this address only
# bind = "10.0.0.5"               # optional: the local address to listen on instead, when the others reach this
                                  # host at an address it does not hold itself (through NAT or a relay)

[codecs.h264]                     # named encoder settings (pipelines.Codec fields)
encoder = "x264enc"               # x264enc | nvh264enc | vaapih264enc | v4l2h264enc | auto
bitrate_kbps = 4000
keyint_frames = 25                # bounded keyframe interval (receivers also ask for one on loss: RTCP PLI)
# vbv_buf_ms = 600                # x264enc rate-control buffer, ms: smaller caps keyframe size (bigger P-frames)

[nodes.cam_a]                     # kind: camera | cloud | display
kind = "camera"
host = "site"
source = "pattern:1280x720@25"    # 'pattern:WxH@FPS' or any teleview source spec (teleview.sources.open_source)
cameras = ["cam_a"]
codec = "h264"
metadata_port = 7447               # optional: lidar scans, rig, per-frame metadata over Zenoh (TCP)
undistort = false                  # optional: remove lens distortion before encoding (needs the rig's model)
scale = [1280, 720]                # optional: scale before encoding

[[streams]]                       # one RTP stream of one camera from a node to a node
camera = "cam_a"
from = "cam_a"
to = "operator"
port = 5600                       # the receiver's port on its host
protocol = "udp"                  # udp | srt
# passphrase_env = "TELEVIEW_SRT_KEY"   # SRT AES key from the environment (or passphrase = "...")
# transcode = { width = 640, height = 360, codec = "h264_low" }   # cloud outputs only
# name = "cam_a_small"            # the camera name the receiver sees (default: camera)

[metadata]                        # optional: TLS and credentials for the metadata engine (paths relative to file)
tls_cert = "node.pem"             # camera nodes' certificate and key
tls_key = "node.key"
tls_root_ca = "ca.pem"            # what displays trust
dictionary_file = "users.txt"     # user:password lines the camera nodes accept
user = "operator"                 # what displays present; the password from the environment
password_env = "TELEVIEW_META_PASSWORD"
```

Every error names the file and line and says what was expected (:class:`TopologyError`).
"""

from __future__ import annotations

import ipaddress
import os
import re
import tomllib
from dataclasses import dataclass, field, fields, replace
from pathlib import Path

from teleview.errors import UserError
from teleview.fields import hint, unknown
from teleview.files import FileError, read_text

from .pattern import pattern_size
from .pipelines import DECODERS, ENCODERS, Codec, Link

__all__ = [
    "Topology",
    "HostSpec",
    "NodeSpec",
    "StreamSpec",
    "TopologyError",
    "load_topology",
    "parse_topology",
]

KINDS = ("camera", "cloud", "display")
_TOP_KEYS = {"topology", "hosts", "codecs", "nodes", "streams", "metadata"}
_META_KEYS = {"tls_cert", "tls_key", "tls_root_ca", "user", "password_env", "dictionary_file"}
_HOST_KEYS = {"address", "netns", "bind"}
_NODE_KEYS = {
    "kind",
    "host",
    "source",
    "cameras",
    "codec",
    "clock",
    "decoder",
    "metadata_port",
    "undistort",
    "scale",
}
_STREAM_KEYS = {
    "camera",
    "from",
    "to",
    "port",
    "protocol",
    "passphrase",
    "passphrase_env",
    "latency_ms",
    "transcode",
    "name",
}
_CODEC_KEYS = {f.name for f in fields(Codec)}


class TopologyError(UserError, ValueError):
    """A topology file is malformed or inconsistent; the message names the file, line and field."""


@dataclass(frozen=True)
class HostSpec:
    name: str
    #: where the other hosts send to and connect to
    address: str
    netns: str | None = None
    #: the local address this host's nodes bind their sockets to (None: ``address``)
    bind: str | None = None

    @property
    def bind_address(self) -> str:
        return self.bind or self.address


@dataclass(frozen=True)
class NodeSpec:
    name: str
    kind: str
    host: str
    source: str | None = None
    cameras: tuple[str, ...] = ()
    codec: Codec = Codec()
    clock: str = "auto"
    #: camera nodes: the TCP port its metadata publisher (Zenoh) listens on; None: no metadata
    metadata_port: int | None = None
    #: camera nodes: undistort before encoding; scale to (width, height) pixels
    undistort: bool = False
    scale: tuple[int, int] | None = None


@dataclass(frozen=True)
class StreamSpec:
    """One camera's stream from node ``src`` to node ``dst``; ``name`` is what the receiver calls it."""

    camera: str
    src: str
    dst: str
    port: int
    protocol: str = "udp"
    passphrase: str | None = None
    latency_ms: int = 40
    transcode: tuple[int | None, int | None, Codec] | None = None
    name: str = ""
    line: int = 0


@dataclass(frozen=True)
class Topology:
    name: str
    hosts: dict[str, HostSpec]
    nodes: dict[str, NodeSpec]
    streams: list[StreamSpec]
    codecs: dict[str, Codec] = field(default_factory=dict)
    path: str = "<string>"
    #: [metadata]: TLS files and credentials for the metadata engine (see metadata.Security), paths resolved
    metadata: dict = field(default_factory=dict)

    def streams_from(self, node: str) -> list[StreamSpec]:
        return [s for s in self.streams if s.src == node]

    def streams_to(self, node: str) -> list[StreamSpec]:
        return [s for s in self.streams if s.dst == node]

    def address(self, node: str) -> str:
        """Where the other nodes reach ``node``."""
        return self.hosts[self.nodes[node].host].address

    def bind_address(self, node: str) -> str:
        """The local address the sockets of ``node`` bind to (its host's ``bind``, else its ``address``)."""
        return self.hosts[self.nodes[node].host].bind_address

    def link(self, stream: StreamSpec) -> Link:
        """The network link of a stream: the receiver's address and port."""
        return Link(
            self.address(stream.dst), stream.port, stream.protocol, stream.passphrase, stream.latency_ms
        )

    def metadata_security(self, role: str):
        """metadata.Security for a 'listener' (camera node) or 'connector' (display); None when not set."""
        if not self.metadata:
            return None
        from .metadata import Security

        m = self.metadata
        if role == "listener":
            return Security(
                tls_cert=m.get("tls_cert"), tls_key=m.get("tls_key"), dictionary_file=m.get("dictionary_file")
            )
        return Security(tls_root_ca=m.get("tls_root_ca"), user=m.get("user"), password=m.get("password"))

    def metadata_endpoints(self) -> list[str]:
        """Zenoh endpoints of every camera node that publishes metadata ('tcp/ADDR:PORT', 'tls/' with TLS)."""
        from .metadata import endpoint

        sec = self.metadata_security("connector")
        return [
            endpoint(self.address(n), s.metadata_port, sec) for n, s in self.nodes.items() if s.metadata_port
        ]

    def nodes_on(self, hosts: set[str]) -> list[str]:
        return [n for n, spec in self.nodes.items() if spec.host in hosts]


# -- locating lines ---------------------------------------------------------------------------------------------
_HEADER = re.compile(r"^\s*(\[\[?)\s*([^\]]+?)\s*\]\]?\s*(#.*)?$")
_KEY = re.compile(r"^\s*([A-Za-z0-9_\-\"']+)\s*=")


def _locate(text: str) -> dict[tuple, int]:
    """Line numbers (1-based) of table headers and keys: (table path, ) and (table path, key)."""
    where: dict[tuple, int] = {}
    table: tuple = ()
    arrays: dict[str, int] = {}
    for i, line in enumerate(text.splitlines(), 1):
        m = _HEADER.match(line)
        if m:
            parts = tuple(p.strip().strip('"').strip("'") for p in m.group(2).split("."))
            if m.group(1) == "[[":
                idx = arrays.get(parts, -1) + 1
                arrays[parts] = idx
                parts = parts + (idx,)
            table = parts
            where.setdefault(table, i)
            continue
        k = _KEY.match(line)
        if k:
            where.setdefault(table + (k.group(1).strip('"').strip("'"),), i)
    return where


class _Ctx:
    def __init__(self, path: str, text: str):
        self.path, self.where = path, _locate(text)

    def line(self, *key) -> int:
        for n in range(len(key), 0, -1):
            if key[:n] in self.where:
                return self.where[key[:n]]
        return 0

    def fail(self, key: tuple, msg: str):
        ln = self.line(*key)
        raise TopologyError(f"{self.path}:{ln}: {msg}" if ln else f"{self.path}: {msg}")


def load_topology(path: str | os.PathLike, *, check_installed: bool = True) -> Topology:
    p = Path(path)
    try:
        text = read_text(p, "a topology TOML file")
    except FileError as exc:
        raise TopologyError(str(exc)) from None
    return parse_topology(text, str(p), check_installed=check_installed)


def parse_topology(text: str, path: str = "<string>", *, check_installed: bool = True) -> Topology:
    """Parse and validate a topology; ``check_installed`` also checks the GStreamer elements each codec needs."""
    try:
        raw = tomllib.loads(text)
    except tomllib.TOMLDecodeError as exc:
        raise TopologyError(f"{path}: not valid TOML: {exc}") from None
    c = _Ctx(path, text)
    _unknown(c, (), raw, _TOP_KEYS, "top-level table")
    name = str(raw.get("topology", {}).get("name", Path(path).stem))

    hosts = {}
    for hname, h in _table(c, raw, "hosts").items():
        _unknown(c, ("hosts", hname), h, _HOST_KEYS, f"host {hname!r}")
        addr = h.get("address")
        try:
            ipaddress.ip_address(addr)
        except (ValueError, TypeError):
            c.fail(
                ("hosts", hname, "address"), f"host {hname!r}: address must be an IP address, got {addr!r}"
            )
        bind = h.get("bind")
        if bind is not None:
            try:
                ipaddress.ip_address(bind)
            except (ValueError, TypeError):
                c.fail(
                    ("hosts", hname, "bind"),
                    f"host {hname!r}: bind must be an IP address of that host, got {bind!r}",
                )
        hosts[hname] = HostSpec(hname, addr, h.get("netns"), bind)
    if not hosts:
        c.fail((), "no [hosts.NAME] table: every node needs a host with an address")

    codecs = {}
    for cname, cd in _table(c, raw, "codecs").items():
        codecs[cname] = _codec(c, ("codecs", cname), cd, f"codec {cname!r}", check_installed)

    nodes = {}
    meta_ports: dict[tuple[str, int], str] = {}
    for nname, nd in _table(c, raw, "nodes").items():
        key = ("nodes", nname)
        _unknown(c, key, nd, _NODE_KEYS, f"node {nname!r}")
        kind = nd.get("kind")
        if kind not in KINDS:
            c.fail(key + ("kind",), f"node {nname!r}: kind must be one of {list(KINDS)}, got {kind!r}")
        host = nd.get("host")
        if host not in hosts:
            c.fail(key + ("host",), f"node {nname!r}: unknown host {host!r}; hosts are {sorted(hosts)}")
        codec = Codec()
        if "codec" in nd:
            if nd["codec"] not in codecs:
                c.fail(
                    key + ("codec",),
                    f"node {nname!r}: unknown codec {nd['codec']!r}; codecs are {sorted(codecs)}",
                )
            codec = codecs[nd["codec"]]
        if "decoder" in nd:
            dec = nd["decoder"]
            if dec not in DECODERS:
                c.fail(
                    key + ("decoder",),
                    f"node {nname!r}: decoder must be one of {list(DECODERS)}, got {dec!r}",
                )
            _installed(c, key + ("decoder",), dec, f"node {nname!r}", check_installed)
            codec = replace(codec, decoder=dec)
        cams: tuple[str, ...] = ()
        source = nd.get("source")
        if kind == "camera":
            if not isinstance(source, str) or not source:
                c.fail(
                    key + ("source",),
                    f"camera node {nname!r}: source must be a source spec string, e.g. 'pattern:1280x720@25'",
                )
            if source.strip().startswith("pattern"):
                try:
                    pattern_size(source)
                except ValueError as exc:
                    c.fail(key + ("source",), f"camera node {nname!r}: {exc}")
            cl = nd.get("cameras")
            if not isinstance(cl, list) or not cl or not all(isinstance(x, str) for x in cl):
                c.fail(
                    key + ("cameras",),
                    f"camera node {nname!r}: cameras must be a non-empty list of camera names",
                )
            cams = tuple(cl)
        clock = nd.get("clock", "auto")
        if clock not in ("auto", "live", "replay"):
            c.fail(
                key + ("clock",), f"node {nname!r}: clock must be 'auto', 'live' or 'replay', got {clock!r}"
            )
        mport = nd.get("metadata_port")
        if mport is not None:
            if kind != "camera":
                c.fail(key + ("metadata_port",), f"node {nname!r}: only camera nodes publish metadata")
            if not isinstance(mport, int) or isinstance(mport, bool) or not (1024 <= mport <= 65535):
                c.fail(
                    key + ("metadata_port",),
                    f"node {nname!r}: metadata_port must be an integer in [1024, 65535], got {mport!r}",
                )
            addr = hosts[host].address
            if (addr, mport) in meta_ports:
                c.fail(
                    key + ("metadata_port",),
                    f"node {nname!r}: metadata_port {mport} on {addr} is already "
                    f"used by node {meta_ports[(addr, mport)]!r}",
                )
            meta_ports[(addr, mport)] = nname
        undistort = nd.get("undistort", False)
        if not isinstance(undistort, bool):
            c.fail(
                key + ("undistort",), f"node {nname!r}: undistort must be true or false, got {undistort!r}"
            )
        scale = nd.get("scale")
        if scale is not None:
            ok = (
                isinstance(scale, list)
                and len(scale) == 2
                and all(isinstance(v, int) and v >= 16 and v % 2 == 0 for v in scale)
            )
            if not ok:
                c.fail(
                    key + ("scale",),
                    f"node {nname!r}: scale must be [width, height], even integers >= 16, got {scale!r}",
                )
            scale = (scale[0], scale[1])
        if (undistort or scale) and kind != "camera":
            c.fail(
                key + ("undistort" if undistort else "scale",),
                f"node {nname!r}: only camera nodes process "
                "frames before encoding (a cloud node scales with a stream's transcode)",
            )
        nodes[nname] = NodeSpec(nname, kind, host, source, cams, codec, clock, mport, undistort, scale)
    if not nodes:
        c.fail((), "no [nodes.NAME] table: a topology needs at least one node")

    streams = []
    raw_streams = raw.get("streams", [])
    if not isinstance(raw_streams, list):
        c.fail(("streams",), "streams must be an array of tables ([[streams]])")
    used: dict[tuple[str, int], int] = {}
    for i, sd in enumerate(raw_streams):
        streams.append(_stream(c, i, sd, hosts, nodes, codecs, used, check_installed))
    meta = _metadata(c, raw.get("metadata", {}), Path(path).parent)
    topo = Topology(name, hosts, nodes, streams, codecs, path, meta)
    _check_flow(c, topo)
    return topo


def _metadata(c: _Ctx, m, base: Path) -> dict:
    if not isinstance(m, dict):
        c.fail(("metadata",), "metadata must be a table [metadata]")
    _unknown(c, ("metadata",), m, _META_KEYS, "[metadata]")
    out = {}
    for k in ("tls_cert", "tls_key", "tls_root_ca", "dictionary_file"):
        if k in m:
            p = Path(m[k]) if Path(m[k]).is_absolute() else base / m[k]
            if not p.is_file():
                c.fail(("metadata", k), f"[metadata] {k}: file {str(p)!r} does not exist")
            out[k] = str(p)
    if ("tls_cert" in out) != ("tls_key" in out):
        c.fail(("metadata",), "[metadata] tls_cert and tls_key go together (the camera nodes' TLS identity)")
    if "user" in m:
        out["user"] = str(m["user"])
        env = m.get("password_env")
        if env is None:
            c.fail(
                ("metadata", "user"),
                "[metadata] user needs password_env (the password comes from the environment)",
            )
        out["password"] = os.environ.get(env)
        if out["password"] is None and "dictionary_file" not in out:
            c.fail(
                ("metadata", "password_env"),
                f"[metadata] environment variable {env!r} (the password) is not set",
            )
    return out


def _table(c: _Ctx, raw: dict, key: str) -> dict:
    val = raw.get(key, {})
    if not isinstance(val, dict) or not all(isinstance(v, dict) for v in val.values()):
        c.fail((key,), f"{key} must be tables [{key}.NAME]")
    return val


def _unknown(c: _Ctx, key: tuple, table: dict, allowed: set, what: str) -> None:
    for k in unknown(table, allowed):
        c.fail(key + (k,), f"{what}: unknown field {k!r} ({hint(k, allowed)})")


def _installed(c: _Ctx, key: tuple, element: str, what: str, check: bool) -> None:
    if not check:
        return
    from .gst import element_available

    if not element_available(element):
        c.fail(key, f"{what}: GStreamer element {element!r} is not installed on this machine")


def _codec(c: _Ctx, key: tuple, cd: dict, what: str, check: bool) -> Codec:
    _unknown(c, key, cd, _CODEC_KEYS, what)
    enc = cd.get("encoder", "x264enc")
    if enc == "auto":
        from .gst import element_available
        from .pipelines import pick_encoder

        enc = pick_encoder(element_available)
    if enc not in ENCODERS:
        c.fail(key + ("encoder",), f"{what}: encoder must be 'auto' or one of {list(ENCODERS)}, got {enc!r}")
    for f in ("preset", "vbv_buf_ms"):  # x264 settings: never silently ignored by a hardware encoder
        if f in cd and cd.get("encoder", "x264enc") not in ("x264enc", "auto"):
            c.fail(key + (f,), f"{what}: {f} applies to x264enc only, not {enc!r}")
    _installed(c, key + ("encoder",), enc, what, check)
    dec = cd.get("decoder", "avdec_h264")
    if dec not in DECODERS:
        c.fail(key + ("decoder",), f"{what}: decoder must be one of {list(DECODERS)}, got {dec!r}")
    _installed(c, key + ("decoder",), dec, what, check)
    for f, lo, hi in (("bitrate_kbps", 50, 200_000), ("keyint_frames", 1, 600), ("vbv_buf_ms", 1, 10_000)):
        v = cd.get(f, getattr(Codec, f))
        if not isinstance(v, int) or isinstance(v, bool) or not (lo <= v <= hi):
            c.fail(key + (f,), f"{what}: {f} must be an integer in [{lo}, {hi}], got {v!r}")
    return Codec(
        enc,
        cd.get("bitrate_kbps", Codec.bitrate_kbps),
        cd.get("keyint_frames", Codec.keyint_frames),
        dec,
        str(cd.get("preset", Codec.preset)),
        cd.get("vbv_buf_ms", Codec.vbv_buf_ms),
    )


def _stream(c, i, sd, hosts, nodes, codecs, used, check) -> StreamSpec:
    key = ("streams", i)
    if not isinstance(sd, dict):
        c.fail(key, f"stream {i + 1}: must be a table")
    _unknown(c, key, sd, _STREAM_KEYS, f"stream {i + 1}")
    what = f"stream {i + 1} ({sd.get('camera')!r} {sd.get('from')!r} -> {sd.get('to')!r})"
    for f in ("camera", "from", "to", "port"):
        if f not in sd:
            c.fail(key, f"{what}: missing field {f!r}")
    src, dst = sd["from"], sd["to"]
    for f, n in (("from", src), ("to", dst)):
        if n not in nodes:
            c.fail(key + (f,), f"{what}: unknown node {n!r}; nodes are {sorted(nodes)}")
    if nodes[src].kind == "display":
        c.fail(key + ("from",), f"{what}: a display node only receives; {src!r} cannot send")
    if nodes[dst].kind == "camera":
        c.fail(key + ("to",), f"{what}: a camera node only sends; {dst!r} cannot receive")
    cam = sd["camera"]
    if nodes[src].kind == "camera" and cam not in nodes[src].cameras:
        c.fail(
            key + ("camera",),
            f"{what}: camera node {src!r} has no camera {cam!r}; it has {list(nodes[src].cameras)}",
        )
    port = sd["port"]
    if not isinstance(port, int) or isinstance(port, bool) or not (1024 <= port <= 65535):
        c.fail(key + ("port",), f"{what}: port must be an integer in [1024, 65535], got {port!r}")
    addr = hosts[nodes[dst].host].address
    if (addr, port) in used:
        c.fail(
            key + ("port",),
            f"{what}: port {port} on {addr} (host {nodes[dst].host!r}) is already used by "
            f"the stream at line {used[(addr, port)]}",
        )
    used[(addr, port)] = c.line(*key)
    proto = sd.get("protocol", "udp")
    if proto not in ("udp", "srt"):
        c.fail(key + ("protocol",), f"{what}: protocol must be 'udp' or 'srt', got {proto!r}")
    if proto == "srt":
        _installed(c, key + ("protocol",), "srtsink", what, check)
    pw = sd.get("passphrase")
    if "passphrase_env" in sd:
        env = sd["passphrase_env"]
        pw = os.environ.get(env)
        if pw is None:
            c.fail(
                key + ("passphrase_env",),
                f"{what}: environment variable {env!r} (the SRT passphrase) is not set",
            )
    if pw is not None:
        if proto != "srt":
            c.fail(
                key + ("passphrase",),
                f"{what}: a passphrase needs protocol = 'srt' (RTP/UDP is not encrypted)",
            )
        if not isinstance(pw, str) or not (10 <= len(pw) <= 79):
            c.fail(key + ("passphrase",), f"{what}: the SRT passphrase must be 10 to 79 characters")
    lat = sd.get("latency_ms", 40)
    if not isinstance(lat, int) or not (0 <= lat <= 5000):
        c.fail(key + ("latency_ms",), f"{what}: latency_ms must be an integer in [0, 5000], got {lat!r}")
    tc = None
    if "transcode" in sd:
        t = sd["transcode"]
        if nodes[src].kind != "cloud":
            c.fail(
                key + ("transcode",),
                f"{what}: only a cloud node transcodes; {src!r} is a {nodes[src].kind} node",
            )
        if not isinstance(t, dict) or set(t) - {"width", "height", "codec"}:
            c.fail(key + ("transcode",), f"{what}: transcode must be a table with width, height and codec")
        w, h = t.get("width"), t.get("height")
        for f, v in (("width", w), ("height", h)):
            if v is not None and (not isinstance(v, int) or v < 16 or v % 2):
                c.fail(
                    key + ("transcode",), f"{what}: transcode {f} must be an even integer >= 16, got {v!r}"
                )
        tcodec = Codec()
        if "codec" in t:
            if t["codec"] not in codecs:
                c.fail(
                    key + ("transcode",), f"{what}: unknown codec {t['codec']!r}; codecs are {sorted(codecs)}"
                )
            tcodec = codecs[t["codec"]]
        tc = (w, h, tcodec)
    name = sd.get("name", cam)
    return StreamSpec(cam, src, dst, port, proto, pw, lat, tc, name, c.line(*key))


def _check_flow(c: _Ctx, topo: Topology) -> None:
    for n, spec in topo.nodes.items():
        ins = topo.streams_to(n)
        seen: dict[str, int] = {}
        for s in ins:
            if s.name in seen:
                c.fail(
                    ("streams",),
                    f"line {s.line}: node {n!r} already receives a stream named {s.name!r} (line "
                    f'{seen[s.name]}); give one a different name = "..."',
                )
            seen[s.name] = s.line
        if spec.kind == "cloud":
            arriving = {s.name for s in ins}
            for s in topo.streams_from(n):
                if s.camera not in arriving:
                    raise TopologyError(
                        f"{c.path}:{s.line}: stream of {s.camera!r} from cloud node {n!r}: no stream "
                        f"named {s.camera!r} arrives there (arriving: {sorted(arriving)})"
                    )
        if spec.kind == "camera":
            sent = {s.camera for s in topo.streams_from(n)}
            for cam in spec.cameras:
                if cam not in sent:
                    c.fail(
                        ("nodes", n, "cameras"), f"camera node {n!r}: camera {cam!r} has no [[streams]] entry"
                    )
