"""A gate in front of every receiver's jitter buffer: only well-formed RTP of the expected payload type from the
current sender passes; everything else is dropped and counted by reason.

Why: GStreamer's rtpjitterbuffer resets itself when the SSRC changes, so stray or forged packets with a valid-looking
header and a random SSRC would reset it again and again and stall a live stream. The gate locks onto one SSRC and
follows a new one only when the current sender has been silent for ``switch_after_s`` (a sender that restarted).
"""

from __future__ import annotations

import threading
import time

from .gst import init

__all__ = ["RtpGuard"]

#: the RTP header is 12 bytes (RFC 3550 section 5.1) plus 4 per CSRC
_MIN = 12


class RtpGuard:
    """Install on a source pad carrying RTP packets; ``counts`` by reason: 'not_rtp', 'truncated',
    'payload_type', 'foreign_ssrc'; 'ssrc_changes' counts accepted sender changes.

    ``sender``: the (host, port) the current SSRC's packets come from (read from udpsrc's address meta when the
    gate locks onto it; None for SRT), where keyframe requests go (:mod:`.keyframes`)."""

    def __init__(self, pad, payload_type: int = 96, switch_after_s: float = 0.5):
        Gst = init()
        self.pt, self.switch_after_ns = payload_type, int(switch_after_s * 1e9)
        self.ssrc: int | None = None
        self.sender: tuple[str, int] | None = None
        #: time.monotonic_ns() when the gate locked onto the current sender
        self.locked_ns: int | None = None
        self._last_ns = 0
        self.counts = {"not_rtp": 0, "truncated": 0, "payload_type": 0, "foreign_ssrc": 0, "ssrc_changes": 0}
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
