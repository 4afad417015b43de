"""Keyframe requests: a receiver that lost packets asks its sender for a keyframe (RTCP PLI) and recovers at once,
instead of waiting up to the bounded keyframe interval.

The path, all in standard pieces:

- receiver: ``rtph264depay request-keyframe=true`` (a gap in sequence numbers), the leaky decoder queue dropping an
  encoded frame, or a caller (``request()``) raise an upstream ``GstForceKeyUnit`` event; :class:`KeyframeRequester`
  catches it at the depayloader and sends an RTCP compound packet (an empty receiver report + a Picture Loss
  Indication, RFC 4585 section 6.3.1) to the address the stream's RTP packets come from (symmetric RTP, RFC 4961:
  no extra port to configure, and it works through NAT);
- sender: its ``multiudpsink`` sends from a socket that :class:`FeedbackSocket` also reads; a PLI (or an RFC 5104
  FIR) naming the stream's SSRC makes it force a keyframe in the encoder (an upstream ``GstForceKeyUnit`` event to
  x264enc and the others). A cloud node that relays passes the request on upstream; one that transcodes forces its
  own encoder.

Both ends rate-limit (a burst of loss asks once; a receiver cannot make a sender send only keyframes) and count:
requests sent and suppressed at the receiver, received, honoured, ignored (foreign SSRC) and malformed at the
sender. Python runs per request, never per packet. SRT links have their own retransmission and no feedback here.
"""

from __future__ import annotations

import logging
import os
import random
import struct
import threading
import time

from .addresses import udp_socket
from .gst import init

__all__ = ["FeedbackSocket", "KeyframeRequester", "pli_packet", "parse_keyframe_requests", "RtcpError"]

log = logging.getLogger("teleview.transport.keyframes")

#: RTCP packet types (RFC 3550, RFC 4585)
_RR, _PSFB = 201, 206
#: a request within this long after a receiver locked onto a sender is counted as 'join', not 'loss'
JOIN_NS = 500_000_000
#: payload-specific feedback formats: PLI (RFC 4585 6.3.1) and FIR (RFC 5104 4.3.1)
_FMT_PLI, _FMT_FIR = 1, 4


class RtcpError(ValueError):
    """A datagram on the feedback port is not a valid RTCP compound packet (the message says which part)."""


def pli_packet(sender_ssrc: int, media_ssrc: int) -> bytes:
    """An RTCP compound packet: an empty receiver report from ``sender_ssrc``, then a PLI for ``media_ssrc``.

    RFC 3550 6.1: a compound packet starts with a report; RFC 4585 6.3.1: PLI is FMT 1 of PT 206, no FCI."""
    rr = struct.pack("!BBHI", 0x80, _RR, 1, sender_ssrc & 0xFFFFFFFF)
    pli = struct.pack("!BBHII", 0x80 | _FMT_PLI, _PSFB, 2, sender_ssrc & 0xFFFFFFFF, media_ssrc & 0xFFFFFFFF)
    return rr + pli


def parse_keyframe_requests(data: bytes) -> list[int]:
    """The media SSRCs asked for a keyframe (PLI or FIR) in one RTCP compound packet.

    Raises :class:`RtcpError` naming the offset and field when the datagram is not RTCP (version, length, a first
    packet that is not SR/RR)."""
    out: list[int] = []
    off, n = 0, len(data)
    if n < 4:
        raise RtcpError(f"RTCP packet of {n} bytes: expected at least a 4-byte header")
    first = True
    while off < n:
        if n - off < 4:
            raise RtcpError(f"RTCP header at byte {off} truncated ({n - off} of 4 bytes)")
        b0, pt, length = struct.unpack_from("!BBH", data, off)
        if b0 >> 6 != 2:
            raise RtcpError(f"RTCP packet at byte {off}: version {b0 >> 6}, expected 2")
        size = 4 * (length + 1)
        if off + size > n:
            raise RtcpError(f"RTCP packet at byte {off}: length field says {size} bytes, {n - off} left")
        if first and pt not in (200, _RR):
            raise RtcpError(f"RTCP compound packet starts with type {pt}, expected SR (200) or RR (201)")
        first = False
        fmt = b0 & 0x1F
        if pt == _PSFB and fmt == _FMT_PLI:
            if size < 12:
                raise RtcpError(f"PLI at byte {off}: {size} bytes, expected 12")
            out.append(struct.unpack_from("!I", data, off + 8)[0])
        elif pt == _PSFB and fmt == _FMT_FIR:
            # FCI entries of 8 bytes: SSRC, sequence number, reserved
            for e in range(off + 12, off + size - 7, 8):
                out.append(struct.unpack_from("!I", data, e)[0])
        off += size
    return out


class FeedbackSocket:
    """The socket a sender's ``multiudpsink`` sends from; RTCP keyframe requests that come back to it call
    ``on_request()`` (at most once per ``min_interval_s``).

    ``ssrc()`` returns the SSRC of the stream (None: not known yet, any is taken). Counts: ``received`` (requests
    naming our stream), ``honoured`` (keyframes forced), ``rate_limited``, ``foreign_ssrc``, ``malformed``.
    ``bind_address``: the local address the socket binds to (the sender's own address; default loopback).
    """

    def __init__(
        self,
        name: str,
        on_request,
        *,
        ssrc=None,
        min_interval_s: float = 0.1,
        bind_address: str = "127.0.0.1",
    ):
        self.name, self.on_request, self._ssrc = name, on_request, ssrc
        self.min_interval_ns = int(min_interval_s * 1e9)
        self.sock = udp_socket(bind_address)
        self.sock.settimeout(0.2)
        self.counts = {"received": 0, "honoured": 0, "rate_limited": 0, "foreign_ssrc": 0, "malformed": 0}
        self.last_error = ""
        self._last_ns = 0
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name=f"rtcp-{name}", daemon=True)

    def attach(self, multiudpsink) -> None:
        """Make ``multiudpsink`` send from this socket (call before the pipeline starts); starts reading."""
        init()
        from gi.repository import Gio

        # GSocket takes ownership of the descriptor it is given: hand it a duplicate
        self._gsock = Gio.Socket.new_from_fd(os.dup(self.sock.fileno()))
        multiudpsink.set_property("close-socket", False)
        multiudpsink.set_property("socket", self._gsock)
        self._thread.start()

    def _loop(self) -> None:
        while not self._stop.is_set():
            try:
                data, addr = self.sock.recvfrom(2048)
            except TimeoutError:
                continue
            except OSError:
                return
            self.handle(data, addr)

    def handle(self, data: bytes, addr=None) -> None:
        """One datagram from a receiver."""
        try:
            ssrcs = parse_keyframe_requests(data)
        except RtcpError as exc:
            self.counts["malformed"] += 1
            self.last_error = f"from {addr}: {exc}"
            log.warning("%s: bad RTCP %s", self.name, self.last_error)
            return
        mine = self._ssrc() if callable(self._ssrc) else self._ssrc
        for s in ssrcs:
            if mine is not None and s != mine:
                self.counts["foreign_ssrc"] += 1
                continue
            self.counts["received"] += 1
            now = time.monotonic_ns()
            if now - self._last_ns < self.min_interval_ns:
                self.counts["rate_limited"] += 1
                continue
            self._last_ns = now
            try:
                self.on_request()
                self.counts["honoured"] += 1
                log.info("%s: keyframe requested by %s", self.name, addr)
            except Exception as exc:  # noqa: BLE001 - a request never stops the stream
                log.warning("%s: keyframe request failed: %s", self.name, exc)

    def close(self) -> None:
        self._stop.set()
        if self._thread.is_alive():
            self._thread.join(timeout=1)
        self.sock.close()
        g = getattr(self, "_gsock", None)
        if g is not None:
            try:
                g.close()
            except Exception:  # noqa: BLE001
                pass


def force_keyframe(element) -> None:
    """Ask ``element`` (an encoder, or anything upstream of one) for a keyframe with SPS/PPS."""
    Gst = init()
    from gi.repository import GstVideo

    element.send_event(GstVideo.video_event_new_upstream_force_key_unit(Gst.CLOCK_TIME_NONE, True, 0))


class KeyframeRequester:
    """Receiver side: upstream ``GstForceKeyUnit`` events leaving the depayloader ``depay`` become RTCP PLI to the
    sender ``guard`` locked onto (its SSRC and address), at most one per ``min_interval_s``.

    Counts: ``sent``, ``suppressed`` (within the interval of the last one), ``no_sender`` (nothing received yet);
    ``reasons``: why requests were made ('join': the first packets of a sender, 'loss': a gap in sequence numbers
    or a frame the decoder could not decode, 'overrun': the decoder queue dropped a frame, 'downstream': a cloud
    node's subscriber asked). ``bind_address``: the local address requests are sent from (the receiver's own, where
    its stream arrives).
    """

    def __init__(self, depay, guard, name: str, *, bind_address: str, min_interval_s: float = 0.25):
        Gst = init()
        from gi.repository import GstVideo

        self._is_fku = GstVideo.video_event_is_force_key_unit
        self.guard, self.name = guard, name
        self.min_interval_ns = int(min_interval_s * 1e9)
        self.ssrc = random.getrandbits(32)
        self.counts = {"sent": 0, "suppressed": 0, "no_sender": 0}
        self.reasons: dict[str, int] = {}
        self._last_ns = 0
        self._lock = threading.Lock()
        self.sock = udp_socket(bind_address)
        self._drop, self._ok = Gst.PadProbeReturn.DROP, Gst.PadProbeReturn.OK
        depay.get_static_pad("sink").add_probe(Gst.PadProbeType.EVENT_UPSTREAM, self._probe)

    def _probe(self, _pad, info):
        ev = info.get_event()
        if ev is not None and self._is_fku(ev):
            # the depayloader also asks at its first packet (a discontinuity): a receiver that joins a running
            # stream gets a keyframe at once instead of waiting for the next one
            joined = self.guard.locked_ns is not None and time.monotonic_ns() - self.guard.locked_ns < JOIN_NS
            self.request("join" if joined else "loss")
            return self._drop  # udpsrc would ignore it; the request is ours to send
        return self._ok

    def request(self, reason: str) -> bool:
        """Send a PLI now unless one went out within the interval; True when sent."""
        now = time.monotonic_ns()
        with self._lock:
            self.reasons[reason] = self.reasons.get(reason, 0) + 1
            if now - self._last_ns < self.min_interval_ns:
                self.counts["suppressed"] += 1
                return False
            addr, media = self.guard.sender, self.guard.ssrc
            if addr is None or media is None:
                self.counts["no_sender"] += 1
                return False
            self._last_ns = now
            self.counts["sent"] += 1
        try:
            self.sock.sendto(pli_packet(self.ssrc, media), addr)
        except OSError as exc:  # an unreachable sender: counted as sent, logged
            log.warning("%s: keyframe request to %s failed: %s", self.name, addr, exc)
        return True

    def stats(self) -> dict:
        with self._lock:
            return {**self.counts, "reasons": dict(self.reasons)}

    def close(self) -> None:
        self.sock.close()
