"""The console's WebSocket protocol.

Server to page, binary: one encoded video access unit, a 24-byte little-endian header then the Annex-B H.264 bytes::

    uint8  stream index (into the 'hello' message's stream list)
    uint8  flags (bit 0: key frame)
    uint16 reserved
    uint32 sequence number of the chunk in its stream
    int64  capture time, ns since the Unix epoch (the rig clock mapped onto the server's wall clock)
    int64  server send time, ns since the Unix epoch

Server to page, text JSON: ``hello`` (streams, augmentations, novel views), ``stats`` (per-stage timing, rates,
drops, latency), ``pong`` (clock sync), ``error`` (a rejected control message, with the reason).

Page to server, text JSON control messages, each validated by :func:`parse_control` (bounded before it is parsed:
size, nesting, number length, see :func:`teleview.untrusted.loads_bounded`); ``{"type": "take_control"}`` (this
page takes control from the page that held it); ``{"type": "display", "streams": {name: width}}`` (the device
pixels this page shows each view at: views are encoded no wider than the widest page shows them); and flow-control
acks,
``{"type": "ack", "bytes": N}`` with N the binary message bytes the page has received so far (:func:`parse_ack`):
the server sends a page that falls behind only what it can take (each stream skips to its next key frame).
"""

from __future__ import annotations

import math
import struct
from dataclasses import dataclass

from teleview.untrusted import UntrustedInputError, loads_bounded, shown

__all__ = [
    "HEADER",
    "pack_chunk",
    "unpack_header",
    "ControlError",
    "parse_control",
    "parse_ack",
    "NOVEL_POSE_LIMITS",
]

HEADER = struct.Struct("<BBHIqq")
FLAG_KEY = 1

#: allowed ranges of the novel-view pose offsets (relative to the view's home pose)
NOVEL_POSE_LIMITS = {
    "yaw_deg": (-60.0, 60.0),
    "pitch_deg": (-30.0, 30.0),
    "x_m": (-5.0, 5.0),
    "y_m": (-3.0, 3.0),
    "z_m": (-2.0, 2.0),
}
MAX_CONTROL_BYTES = 4096


def pack_chunk(stream_index: int, key: bool, seq: int, capture_ns: int, send_ns: int, data: bytes) -> bytes:
    return HEADER.pack(stream_index, FLAG_KEY if key else 0, 0, seq & 0xFFFFFFFF, capture_ns, send_ns) + data


def unpack_header(message: bytes) -> dict:
    if len(message) < HEADER.size:
        raise ValueError(f"chunk of {len(message)} bytes is shorter than the {HEADER.size}-byte header")
    index, flags, _, seq, capture_ns, send_ns = HEADER.unpack_from(message)
    return {
        "stream": index,
        "key": bool(flags & FLAG_KEY),
        "seq": seq,
        "capture_ns": capture_ns,
        "send_ns": send_ns,
    }


class ControlError(ValueError):
    """A control message was malformed; the text says what was expected."""


@dataclass(frozen=True)
class Control:
    type: str
    body: dict


def _number(body: dict, key: str, lo: float, hi: float) -> float:
    val = body.get(key, 0.0)
    if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
        raise ControlError(f"field {shown(key)} must be a finite number, got {shown(val)}")
    if not lo <= val <= hi:
        raise ControlError(f"field {shown(key)} must lie in [{lo}, {hi}], got {val}")
    return float(val)


def parse_ack(text: str) -> int | None:
    """The byte count of a flow-control ack ``{"type": "ack", "bytes": N}`` (N a non-negative integer below 2**53);
    None for anything else (which is then validated as a control message)."""
    try:
        msg = loads_bounded(text, 64)
    except UntrustedInputError:
        return None
    if not isinstance(msg, dict) or msg.keys() != {"type", "bytes"} or msg["type"] != "ack":
        return None
    n = msg["bytes"]
    if isinstance(n, bool) or not isinstance(n, int) or not 0 <= n < 2**53:
        return None
    return n


def parse_control(text: str | bytes, augmentations: set[str], novel_views: set[str]) -> Control:
    """Validate one control message. Raises ControlError naming the field and what was expected."""
    try:
        msg = loads_bounded(text, MAX_CONTROL_BYTES)
    except UntrustedInputError as exc:
        raise ControlError(f"control message rejected: {exc}") from None
    if not isinstance(msg, dict):
        raise ControlError("control message must be a JSON object")
    kind = msg.get("type")
    if kind == "take_control":
        if set(msg) != {"type"}:
            raise ControlError(f"unknown fields {shown(sorted(set(msg) - {'type'}))} in take_control")
        return Control("take_control", {})
    if kind == "toggle":
        name = msg.get("augmentation")
        if name not in augmentations:
            raise ControlError(
                f"field 'augmentation' must be one of {sorted(augmentations)}, got {shown(name)}"
            )
        if not isinstance(msg.get("enabled"), bool):
            raise ControlError(f"field 'enabled' must be true or false, got {shown(msg.get('enabled'))}")
        return Control("toggle", {"augmentation": name, "enabled": msg["enabled"]})
    if kind == "novel_pose":
        view = msg.get("view")
        if view not in novel_views:
            raise ControlError(f"field 'view' must be one of {sorted(novel_views)}, got {shown(view)}")
        unknown = set(msg) - {"type", "view", *NOVEL_POSE_LIMITS}
        if unknown:
            raise ControlError(f"unknown fields {shown(sorted(unknown))} in novel_pose")
        body = {k: _number(msg, k, lo, hi) for k, (lo, hi) in NOVEL_POSE_LIMITS.items()}
        return Control("novel_pose", {"view": view, **body})
    if kind == "ping":
        t = msg.get("client_ms")
        if isinstance(t, bool) or not isinstance(t, int | float) or not math.isfinite(t):
            raise ControlError(f"field 'client_ms' must be a finite number, got {shown(t)}")
        return Control("ping", {"client_ms": float(t)})
    if kind == "display":
        streams = msg.get("streams")
        if not isinstance(streams, dict) or len(streams) > 64:
            raise ControlError(
                "field 'streams' must be an object of stream name -> displayed width in pixels"
            )
        out_w = {}
        for name, val in streams.items():
            if isinstance(val, bool) or not isinstance(val, int) or not 16 <= val <= 16384:
                raise ControlError(
                    f"displayed width of {shown(name)} must be an integer 16 to 16384, got {shown(val)}"
                )
            out_w[name] = val
        return Control("display", {"streams": out_w})
    if kind == "latency_report":
        streams = msg.get("streams")
        if not isinstance(streams, dict) or len(streams) > 64:
            raise ControlError("field 'streams' must be an object of stream name -> median latency ms")
        out = {}
        for name, val in streams.items():
            if (
                not isinstance(name, str)
                or isinstance(val, bool)
                or not isinstance(val, int | float)
                or not math.isfinite(val)
            ):
                raise ControlError(
                    f"latency of stream {shown(name)} must be a finite number, got {shown(val)}"
                )
            out[name] = float(val)
        return Control("latency_report", {"streams": out})
    raise ControlError(
        "field 'type' must be one of toggle, novel_pose, ping, latency_report, display, take_control; "
        f"got {shown(kind)}"
    )
