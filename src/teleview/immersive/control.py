"""The immersive page's control channel: validated JSON messages and the dead-man timeout.

Page to server, text JSON, one object per message::

    {"type": "drive", "seq": 12, "throttle": 0.5, "steer": -0.2}      throttle, steer in [-1, 1]; seq >= 0 integer
    {"type": "viewpoint", "name": "overhead" | "ground"}
    {"type": "augmentation", "name": "none" | "A1" | "A2" | "A3"}
    {"type": "ping", "client_ms": 1.7e12}
    {"type": "presented", "frame_id": 41}                       the page drew that frame (flow control)
    {"type": "study", "action": "start" | "end"}                 study mode: start the attempt, or give up on it
    {"type": "answers", "kind": "ratings" | "ssq", "values": {"task_difficulty": 4, ...}}
    {"type": "report", "control_latency_ms": [..], "frame_ms": [..], "video_latency_ms": [..]}   page measurements
    {"type": "take_control"}                                      this page takes control from the one that held it

Each message is bounded before it is parsed (size, nesting, number length: :func:`teleview.untrusted.loads_bounded`).

A message that fails validation raises :class:`TaskControlError` naming the field and what was expected; the
server rejects it, counts it and keeps the vehicle's last valid command (or stops it, see :class:`DeadMan`).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

from teleview.untrusted import UntrustedInputError, loads_bounded, shown

__all__ = [
    "TaskControlError",
    "TaskControl",
    "parse_task_control",
    "DeadMan",
    "VIEWPOINTS",
    "AUGMENTATIONS",
    "MAX_MESSAGE_BYTES",
    "DEADMAN_TIMEOUT_S",
    "CONTROL_TYPES",
]

VIEWPOINTS = ("overhead", "ground")
AUGMENTATIONS = ("none", "A1", "A2", "A3")
MAX_MESSAGE_BYTES = 8192
MAX_REPORT_VALUES = 256
DEADMAN_TIMEOUT_S = 0.5
_FIELDS = {
    "drive": {"type", "seq", "throttle", "steer"},
    "viewpoint": {"type", "name"},
    "augmentation": {"type", "name"},
    "ping": {"type", "client_ms"},
    "presented": {"type", "frame_id"},
    "study": {"type", "action"},
    "answers": {"type", "kind", "values"},
    "report": {"type", "control_latency_ms", "frame_ms", "video_latency_ms"},
    "take_control": {"type"},
}
#: the message types that drive the vehicle or change the task: accepted only from the page in control
CONTROL_TYPES = frozenset({"drive", "viewpoint", "augmentation", "study", "answers"})


class TaskControlError(ValueError):
    """A control message was malformed or out of range; the text says which field and what was expected."""


@dataclass(frozen=True)
class TaskControl:
    type: str
    body: dict


def _finite(msg: dict, key: str, lo: float | None = None, hi: float | None = None) -> float:
    if key not in msg:
        raise TaskControlError(f"{msg.get('type')} message lacks field {shown(key)}")
    val = msg[key]
    if isinstance(val, bool) or not isinstance(val, int | float) or not math.isfinite(val):
        raise TaskControlError(f"field {shown(key)} must be a finite number, got {shown(val)}")
    if lo is not None and not lo <= val <= hi:
        raise TaskControlError(f"field {shown(key)} must lie in [{lo}, {hi}], got {val}")
    return float(val)


def _series(msg: dict, key: str) -> list[float]:
    vals = msg.get(key, [])
    if not isinstance(vals, list) or len(vals) > MAX_REPORT_VALUES:
        raise TaskControlError(f"field {shown(key)} must be a list of at most {MAX_REPORT_VALUES} numbers")
    out = []
    for v in vals:
        if isinstance(v, bool) or not isinstance(v, int | float) or not math.isfinite(v) or not 0 <= v < 1e6:
            raise TaskControlError(f"field {shown(key)} must hold milliseconds in [0, 1e6), got {shown(v)}")
        out.append(float(v))
    return out


def parse_task_control(text: str | bytes) -> TaskControl:
    """Validate one control message. Raises TaskControlError naming the field and what was expected."""
    try:
        msg = loads_bounded(text, MAX_MESSAGE_BYTES)
    except UntrustedInputError as exc:
        raise TaskControlError(f"control message rejected: {exc}") from None
    if not isinstance(msg, dict):
        raise TaskControlError("control message must be a JSON object")
    kind = msg.get("type")
    if not isinstance(kind, str) or kind not in _FIELDS:
        raise TaskControlError(f"field 'type' must be one of {sorted(_FIELDS)}, got {shown(kind)}")
    unknown = set(msg) - _FIELDS[kind]
    if unknown:
        raise TaskControlError(f"unknown fields {shown(sorted(unknown))} in {kind} message")
    if kind == "take_control":
        return TaskControl("take_control", {})
    if kind == "drive":
        seq = msg.get("seq")
        if isinstance(seq, bool) or not isinstance(seq, int) or not 0 <= seq < 2**53:
            raise TaskControlError(f"field 'seq' must be an integer in [0, 2^53), got {shown(seq)}")
        return TaskControl(
            "drive",
            {"seq": seq, "throttle": _finite(msg, "throttle", -1, 1), "steer": _finite(msg, "steer", -1, 1)},
        )
    if kind in ("viewpoint", "augmentation"):
        allowed = VIEWPOINTS if kind == "viewpoint" else AUGMENTATIONS
        if msg.get("name") not in allowed:
            raise TaskControlError(
                f"field 'name' must be one of {list(allowed)}, got {shown(msg.get('name'))}"
            )
        return TaskControl(kind, {"name": msg["name"]})
    if kind == "presented":
        fid = msg.get("frame_id")
        if isinstance(fid, bool) or not isinstance(fid, int) or not 0 <= fid < 2**53:
            raise TaskControlError(f"field 'frame_id' must be an integer in [0, 2^53), got {shown(fid)}")
        return TaskControl("presented", {"frame_id": fid})
    if kind == "study":
        if msg.get("action") not in ("start", "end"):
            raise TaskControlError(f"field 'action' must be 'start' or 'end', got {shown(msg.get('action'))}")
        return TaskControl("study", {"action": msg["action"]})
    if kind == "answers":
        if msg.get("kind") not in ("ratings", "ssq"):
            raise TaskControlError(f"field 'kind' must be 'ratings' or 'ssq', got {shown(msg.get('kind'))}")
        vals = msg.get("values")
        if not isinstance(vals, dict) or len(vals) > 64:
            raise TaskControlError("field 'values' must be an object of at most 64 question -> answer")
        for name, v in vals.items():
            if (
                len(name) > 64
                or isinstance(v, bool)
                or not isinstance(v, int | float)
                or not math.isfinite(v)
            ):
                raise TaskControlError(f"answer {shown(name)} must be a finite number, got {shown(v)}")
        return TaskControl("answers", {"kind": msg["kind"], "values": dict(vals)})
    if kind == "ping":
        return TaskControl("ping", {"client_ms": _finite(msg, "client_ms")})
    return TaskControl(
        "report", {k: _series(msg, k) for k in ("control_latency_ms", "frame_ms", "video_latency_ms")}
    )


class DeadMan:
    """Stops the vehicle when no valid drive message arrived for ``timeout_s`` (monotonic seconds).

    ``feed(now_s)`` on every valid drive message; ``alive(now_s)`` before applying the held command. ``trips``
    counts the times the channel went quiet while a command was held.
    """

    def __init__(self, timeout_s: float = DEADMAN_TIMEOUT_S):
        if not timeout_s > 0:
            raise ValueError(f"dead-man timeout must be positive, got {timeout_s}")
        self.timeout_s = timeout_s
        self.trips = 0
        self._last_s: float | None = None
        self._tripped = True

    def feed(self, now_s: float) -> None:
        self._last_s = now_s
        self._tripped = False

    def alive(self, now_s: float) -> bool:
        if self._last_s is None:
            return False
        if now_s - self._last_s > self.timeout_s:
            if not self._tripped:
                self.trips += 1
                self._tripped = True
            return False
        return True
