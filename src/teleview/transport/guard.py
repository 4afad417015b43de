"""A gate in front of every receiver's jitter buffer: only well-formed RTP of the expected payload type from the
current sender passes; everything else is dropped and counted by reason.

Why: GStreamer's rtpjitterbuffer resets itself when the SSRC changes, so stray or forged packets with a valid-looking
header and a random SSRC would reset it again and again and stall a live stream. The gate locks onto one SSRC and
follows a new one only when the current sender has been silent for ``switch_after_s`` (a sender that restarted).

Two implementations of one rule set: :meth:`RtpGuard.check`, here in Python, and the C element ``tvrtpguard``
(native/tvrtpguard.c, built by ``make native``), which receivers put in front of their jitter buffer when it is
built. :meth:`RtpGuard.on` reads the element's counts when the pipeline has one, else gates from a pad probe.
The C gate exists for latency: a Python probe takes the GIL for every packet, and a 720p keyframe's ~130 packets
queued behind the node's other Python threads (11 ms in transit instead of 4 ms).
"""

from __future__ import annotations

import logging
import threading
import time

from .gst import init

log = logging.getLogger("teleview.transport.guard")

__all__ = ["RtpGuard"]

#: the RTP header is 12 bytes (RFC 3550 section 5.1) plus 4 per CSRC
_MIN = 12


#: the reasons a packet is dropped, then the count of accepted sender changes: the keys of ``RtpGuard.counts``
REASONS = ("not_rtp", "truncated", "payload_type", "foreign_ssrc")


class RtpGuard:
    """Install on a source pad carrying RTP packets; ``counts`` by reason: 'not_rtp', 'truncated',
    'payload_type', 'foreign_ssrc'; 'ssrc_changes' counts accepted sender changes.

    ``sender``: the (host, port) the current SSRC's packets come from (read from udpsrc's address meta when the
    gate locks onto it; None for SRT), where keyframe requests go (:mod:`.keyframes`)."""

    @classmethod
    def on(cls, pipeline, payload_type: int = 96, switch_after_s: float = 0.5):
        """The gate of a receiving pipeline: its ``tvrtpguard`` named 'guard' if it has one (:class:`NativeRtpGuard`),
        else a Python probe on the sink pad of its jitter buffer 'jb'."""
        element = pipeline.get_by_name("guard")
        if element is not None:
            return NativeRtpGuard(element, payload_type, switch_after_s)
        _notice_python_gate()
        return cls(pipeline.get_by_name("jb").get_static_pad("sink"), payload_type, switch_after_s)

    def __init__(self, pad, payload_type: int = 96, switch_after_s: float = 0.5):
        Gst = init()
        self.pt, self.switch_after_ns = payload_type, int(switch_after_s * 1e9)
        self.ssrc: int | None = None
        self.sender: tuple[str, int] | None = None
        #: time.monotonic_ns() when the gate locked onto the current sender
        self.locked_ns: int | None = None
        self._last_ns = 0
        self.counts = dict.fromkeys((*REASONS, "ssrc_changes"), 0)
        self._lock = threading.Lock()
        self._ok = Gst.PadProbeReturn.OK
        self._drop = Gst.PadProbeReturn.DROP
        pad.add_probe(Gst.PadProbeType.BUFFER, self._probe)

    @property
    def dropped(self) -> int:
        return sum(v for k, v in self.counts.items() if k != "ssrc_changes")

    def _probe(self, _pad, info):
        buf = info.get_buffer()
        n = buf.get_size()
        head = buf.extract_dup(0, min(n, _MIN))
        locked = self.ssrc
        reason = self.check(head, n)
        if reason is None:
            if self.ssrc != locked:  # a new sender (rare): remember where it sends from
                self.sender = _source_address(buf)
                self.locked_ns = time.monotonic_ns()
            return self._ok
        with self._lock:
            self.counts[reason] += 1
        return self._drop

    def check(self, head: bytes, size: int) -> str | None:
        """None to pass the packet, else why it is dropped (and the SSRC lock updated)."""
        if len(head) < 2 or head[0] >> 6 != 2:
            return "not_rtp"
        cc = head[0] & 0x0F
        if size < _MIN + 4 * cc + 1 or len(head) < _MIN:
            return "truncated"
        if head[1] & 0x7F != self.pt:
            return "payload_type"
        ssrc = int.from_bytes(head[8:12], "big")
        now = time.monotonic_ns()
        if ssrc != self.ssrc:
            if self.ssrc is not None and now - self._last_ns < self.switch_after_ns:
                return "foreign_ssrc"
            if self.ssrc is not None:
                with self._lock:
                    self.counts["ssrc_changes"] += 1
            self.ssrc = ssrc
        self._last_ns = now
        return None


class NativeRtpGuard:
    """The C gate ``tvrtpguard`` in a pipeline, read like :class:`RtpGuard` (``counts``, ``dropped``, ``ssrc``,
    ``sender``, ``locked_ns``); ``passed`` counts the packets let through."""

    def __init__(self, element, payload_type: int = 96, switch_after_s: float = 0.5):
        self.element = element
        element.set_property("pt", int(payload_type))
        element.set_property("switch-after", int(switch_after_s * 1e9))

    def _stats(self):
        return self.element.get_property("stats")

    @property
    def counts(self) -> dict[str, int]:
        st = self._stats()
        return {k: int(st.get_value(k)) for k in (*REASONS, "ssrc_changes")}

    @property
    def dropped(self) -> int:
        st = self._stats()
        return sum(int(st.get_value(k)) for k in REASONS)

    @property
    def passed(self) -> int:
        return int(self._stats().get_value("passed"))

    @property
    def ssrc(self) -> int | None:
        st = self._stats()
        return int(st.get_value("ssrc")) if st.get_value("locked") else None

    @property
    def locked_ns(self) -> int | None:
        st = self._stats()
        return int(st.get_value("locked_ns")) if st.get_value("locked") else None

    @property
    def sender(self) -> tuple[str, int] | None:
        st = self._stats()
        host = st.get_value("sender_host") if st.has_field("sender_host") else None
        return (host, int(st.get_value("sender_port"))) if host else None


#: the notice that the C gate is not built, said once per process (at the first receiver gated in Python)
NATIVE_MISSING = (
    "teleview's C RTP gate (tvrtpguard) is not built, so receivers gate packets in Python, which adds latency "
    "under load: run `make native` in a checkout, or install a wheel built where GStreamer's development files are"
)
_noticed = threading.Event()


def _notice_python_gate() -> None:
    """Log :data:`NATIVE_MISSING` once, when the element is not installed (a pipeline built without the gate on
    purpose, where it is installed, gets no notice)."""
    if _noticed.is_set():
        return
    from .gst import element_available

    if not element_available("tvrtpguard"):
        _noticed.set()
        log.warning(NATIVE_MISSING)


def _source_address(buf) -> tuple[str, int] | None:
    """The (host, port) udpsrc received ``buf`` from, or None (no address meta: not from udpsrc)."""
    import gi

    gi.require_version("GstNet", "1.0")
    from gi.repository import GstNet

    meta = GstNet.buffer_get_net_address_meta(buf)
    if meta is None or meta.addr is None:
        return None
    try:
        return meta.addr.get_address().to_string(), int(meta.addr.get_port())
    except AttributeError:  # not an inet address
        return None
