"""Keyframe requests: RTCP PLI from a receiver that lost a frame, a forced keyframe at the sender, recovery at once.

Oracles: the packet layouts of RFC 3550 (receiver report) and RFC 4585 section 6.3.1 (PLI), written out byte by byte
here and read back by GStreamer's own RTCP parser (GstRtp.RTCPBuffer); for recovery, the exact image the source drew
for every frame (a textured picture that moves 8 pixels a frame, so a decoder that lost a reference frame shows the
wrong picture until it gets a keyframe) and a relay on loopback that drops one whole frame's packets and counts the
RTCP it passes back.
"""

from __future__ import annotations

import socket
import struct
import threading
import time

import numpy as np
import pytest

from teleview.sensors import Frame

gi = pytest.importorskip("gi")

from teleview.transport.camera_node import CameraNode  # noqa: E402
from teleview.transport.display_node import DisplaySource  # noqa: E402
from teleview.transport.keyframes import (  # noqa: E402
    FeedbackSocket,
    RtcpError,
    parse_keyframe_requests,
    pli_packet,
)
from teleview.transport.pattern import PatternSource  # noqa: E402
from teleview.transport.pipelines import Codec, Link  # noqa: E402

# RFC 3550 6.4.2 receiver report with no report blocks: V=2 P=0 RC=0 (0x80), PT=201 (0xc9), length 1, SSRC;
# RFC 4585 6.1/6.3.1 PLI: V=2 P=0 FMT=1 (0x81), PT=206 (0xce), length 2, sender SSRC, media SSRC, no FCI
GOLDEN_PLI = bytes.fromhex("80c90001 1122334481ce0002 11223344 aabbccdd")


def test_transport_pli_golden_bytes_and_gstreamer_reads_them():
    pkt = pli_packet(0x11223344, 0xAABBCCDD)
    assert pkt == GOLDEN_PLI
    assert parse_keyframe_requests(pkt) == [0xAABBCCDD]
    # GStreamer's RTCP parser, an independent reader, sees an RR then a PSFB PLI for the media SSRC
    from teleview.transport.gst import init

    Gst = init()  # loads Gst and GstRtp 1.0
    from gi.repository import GstRtp

    assert GstRtp.RTCPBuffer.validate_data(pkt)
    buf = Gst.Buffer.new_wrapped(pkt)
    rtcp = GstRtp.RTCPBuffer()
    assert GstRtp.RTCPBuffer.map(buf, Gst.MapFlags.READ, rtcp)
    packet = GstRtp.RTCPPacket()
    assert rtcp.get_first_packet(packet)
    assert packet.get_type() == GstRtp.RTCPType.RR
    assert packet.move_to_next()
    assert packet.get_type() == GstRtp.RTCPType.PSFB
    assert packet.fb_get_type() == GstRtp.RTCPFBType.PSFB_TYPE_PLI
    assert packet.fb_get_media_ssrc() == 0xAABBCCDD
    assert packet.fb_get_sender_ssrc() == 0x11223344
    rtcp.unmap()


def test_transport_fir_is_a_keyframe_request_too():
    # RFC 5104 4.3.1: FIR is FMT 4 of PT 206, media SSRC field 0, FCI entries of (SSRC, seq nr, 3 reserved bytes)
    rr = bytes.fromhex("80c90001 00000001")
    fir = bytes.fromhex("84ce0004 00000001 000000000a0b0c0d 07000000")
    assert parse_keyframe_requests(rr + fir) == [0x0A0B0C0D]


@pytest.mark.parametrize(
    ("data", "says"),
    [
        (b"\x80\xc9", "at least a 4-byte header"),
        (bytes.fromhex("40c90001 11223344"), "version 1, expected 2"),
        (bytes.fromhex("80c90005 11223344"), "length field says 24 bytes, 8 left"),
        (bytes.fromhex("81ce0002 11223344 aabbccdd"), "starts with type 206"),
        (bytes.fromhex("80c90001 11223344 81ce0001 11223344"), "PLI at byte 8: 8 bytes, expected 12"),
        (bytes.fromhex("80c90001 11223344 81"), "header at byte 8 truncated"),
    ],
)
def test_transport_malformed_rtcp_is_refused_with_its_fault(data, says):
    with pytest.raises(RtcpError, match=says):
        parse_keyframe_requests(data)


def test_transport_sender_counts_and_rate_limits_requests():
    """The sender honours a PLI for its own SSRC, at most once per interval; foreign and malformed are counted."""
    forced = []
    fb = FeedbackSocket("t", lambda: forced.append(1), ssrc=0xAABBCCDD, min_interval_s=0.2)
    try:
        fb.handle(pli_packet(1, 0xAABBCCDD))
        fb.handle(pli_packet(1, 0xAABBCCDD))  # within 0.2 s: rate limited
        fb.handle(pli_packet(1, 0x01020304))  # another stream's SSRC
        fb.handle(b"\x00garbage")
        time.sleep(0.25)
        fb.handle(pli_packet(2, 0xAABBCCDD))
    finally:
        fb.close()
    assert len(forced) == 2
    assert fb.counts == {"received": 3, "honoured": 2, "rate_limited": 1, "foreign_ssrc": 1, "malformed": 1}
    assert "version 0" in fb.last_error


# -- recovery over a lossy link ---------------------------------------------------------------------------------

W, H, SHIFT = 320, 240, 8
KEYINT = 100  # 4 s at 25 fps: far longer than a keyframe request takes
DROP_FRAME = 30  # the relay drops every packet of the 30th frame it sees (the source's frame 29)
DROP_SEQ = DROP_FRAME - 1


def _texture() -> np.ndarray:
    """8 x 8 blocks of random colours (seeded): a picture where an 8-pixel error is plain to see."""
    rng = np.random.default_rng(3)
    blocks = rng.integers(0, 256, (H // 8, W // 8, 3), dtype=np.uint8)
    return np.repeat(np.repeat(blocks, 8, axis=0), 8, axis=1)


TEXTURE = _texture()


def expected_image(seq: int) -> np.ndarray:
    return np.roll(TEXTURE, (seq * SHIFT) % W, axis=1)


class Moving(PatternSource):
    """The texture moved by SHIFT pixels a frame; remembers (capture_ns -> seq) of what it hands out."""

    def __init__(self, *a, **k):
        super().__init__(*a, **k)
        self.seq_of: dict[int, int] = {}

    def read(self, timeout_s=None):
        f = super().read(timeout_s)
        if not isinstance(f, Frame):
            return f
        self.seq_of[f.capture_ns] = f.seq
        return Frame(expected_image(f.seq), f.camera, f.capture_ns, f.seq)


class LossyRelay:
    """camera -> relay -> display on loopback; drops all packets of one frame (by RTP timestamp) and passes the
    display's RTCP back to the camera's socket (``feedback=False``: a one-way link, RTCP dropped)."""

    def __init__(self, to_port: int, *, feedback: bool):
        self.a = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the camera
        self.a.bind(("127.0.0.1", 0))
        self.b = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)  # faces the display
        self.b.bind(("127.0.0.1", 0))
        self.port, self.to = self.a.getsockname()[1], ("127.0.0.1", to_port)
        self.feedback = feedback
        self.camera_addr = None
        self.timestamps: list[int] = []
        self.dropped = 0
        self.rtcp_passed = 0
        self.rtcp_blocked = 0
        self._stop = threading.Event()
        self._threads = [threading.Thread(target=f, daemon=True) for f in (self._forward, self._back)]
        for s in (self.a, self.b):
            s.settimeout(0.1)
        for t in self._threads:
            t.start()

    def _forward(self):
        while not self._stop.is_set():
            try:
                pkt, addr = self.a.recvfrom(65536)
            except TimeoutError:
                continue
            self.camera_addr = addr
            ts = struct.unpack_from("!I", pkt, 4)[0]
            if not self.timestamps or self.timestamps[-1] != ts:
                self.timestamps.append(ts)
            if len(self.timestamps) == DROP_FRAME:
                self.dropped += 1
                continue
            self.b.sendto(pkt, self.to)

    def _back(self):
        while not self._stop.is_set():
            try:
                pkt, _ = self.b.recvfrom(65536)
            except TimeoutError:
                continue
            if self.feedback and self.camera_addr is not None:
                self.a.sendto(pkt, self.camera_addr)
                self.rtcp_passed += 1
            else:
                self.rtcp_blocked += 1

    def close(self):
        self._stop.set()
        for t in self._threads:
            t.join(1)
        self.a.close(), self.b.close()


def _free_port() -> int:
    s = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    s.bind(("127.0.0.1", 0))
    port = s.getsockname()[1]
    s.close()
    return port


def run_lossy(feedback: bool, seconds: float = 3.0):
    port = _free_port()
    disp = DisplaySource({"c": Link("127.0.0.1", port)})
    relay = LossyRelay(port, feedback=feedback)
    src = Moving(["c"], W, H, 25, duration_s=seconds)
    node = CameraNode(
        src, {"c": [Link("127.0.0.1", relay.port)]}, Codec(bitrate_kbps=1500, keyint_frames=KEYINT)
    )
    node.start()
    frames = []
    t_end = time.monotonic() + seconds + 6
    while time.monotonic() < t_end:
        f = disp.read(timeout_s=0.2)
        if f is not None:
            frames.append(f)
        elif node.wait(0) and frames and time.monotonic() > t_end - 5:
            break
    node.stop()
    cam_stats, disp_stats = node.stats(), disp.stats()["c"]
    disp.close(), relay.close()
    # per received frame: its sequence number and how far the picture is from what was drawn
    errors = [
        (
            src.seq_of[f.capture_ns],
            float(np.abs(f.image.astype(np.int16) - expected_image(src.seq_of[f.capture_ns])).mean()),
        )
        for f in frames
    ]
    return errors, relay, cam_stats, disp_stats


CLEAN_MAE = (
    12.0  # mean absolute error of a correctly decoded frame at 1.5 Mbit/s is a few levels; a frame 8 px off
)
# on this texture is ~85 (the mean |a - b| of two independent uniform bytes)


def _recovery_frames(errors) -> tuple[int, int]:
    """(frames after the dropped one that were wrong, the first clean frame's number after which all are clean)."""
    after = [(s, e) for s, e in errors if s > DROP_SEQ]
    bad = [s for s, e in after if e > CLEAN_MAE]
    first_clean = next((s for s, e in after if e <= CLEAN_MAE and not any(b > s for b in bad)), None)
    return len(bad), first_clean


@pytest.mark.slow
def test_transport_keyframe_request_recovers_before_the_keyframe_interval():
    """One frame's packets dropped: with RTCP PLI the picture is right again within a few frames; on a one-way
    link (RTCP dropped by the relay, same code otherwise) only at the next periodic keyframe."""
    errors, relay, cam, disp = run_lossy(feedback=True)
    assert relay.dropped > 0
    drop_seq = DROP_SEQ
    clean_before = [e for s, e in errors if s < drop_seq - 1]
    assert clean_before and max(clean_before[5:]) <= CLEAN_MAE, "frames before the loss decode cleanly"
    n_bad, first_clean = _recovery_frames(errors)
    assert first_clean is not None
    recovered_after = first_clean - drop_seq
    # the request: the display sent it ('loss'), the relay passed it back, the camera forced a keyframe
    req = disp["keyframe_requests"]
    assert req["reasons"].get("loss", 0) >= 1 and req["sent"] >= 1
    assert relay.rtcp_passed >= req["sent"]
    honoured = cam["keyframe_requests"]["c"]["honoured"]
    assert honoured >= 1 and cam["keyframe_requests"]["c"]["malformed"] == 0
    # within 10 frames (400 ms: jitter buffer wait + request + one encode), far sooner than KEYINT (100 frames)
    assert recovered_after <= 10, (recovered_after, errors[drop_seq - 2 : drop_seq + 15])

    errors0, relay0, cam0, disp0 = run_lossy(feedback=False)
    assert relay0.dropped > 0 and relay0.rtcp_passed == 0 and relay0.rtcp_blocked >= 1
    assert disp0["keyframe_requests"]["sent"] >= 1  # asked, but nothing came back
    assert cam0["keyframe_requests"]["c"]["received"] == 0
    n_bad0, first_clean0 = _recovery_frames(errors0)
    # without the request the loss shows until the next keyframe: the oracle sees the damage it must see
    assert n_bad0 >= 20, errors0[drop_seq - 2 : drop_seq + 25]
    if (
        first_clean0 is not None
    ):  # recovered at the periodic keyframe (KEYINT frames after the stream's first)
        assert first_clean0 - drop_seq >= 20
    assert n_bad <= n_bad0 / 3


@pytest.mark.slow
@pytest.mark.parametrize("transcode", [False, True], ids=["relay", "transcode"])
def test_transport_keyframe_request_through_a_cloud_node(transcode):
    """camera -> cloud -> lossy relay -> display, one frame dropped after the cloud: a relaying cloud passes the
    display's request on to the camera; a transcoding one makes the keyframe itself and leaves the camera alone."""
    from teleview.transport.cloud_node import CloudNode, Route, Transcode

    disp_port, cloud_port = _free_port(), _free_port()
    disp = DisplaySource({"c": Link("127.0.0.1", disp_port)})
    relay = LossyRelay(disp_port, feedback=True)
    codec = Codec(bitrate_kbps=1500, keyint_frames=KEYINT)
    tc = Transcode(codec=codec) if transcode else None
    cloud = CloudNode(
        [Route("c", Link("127.0.0.1", cloud_port), [(Link("127.0.0.1", relay.port), tc)])]
    ).start()
    src = Moving(["c"], W, H, 25, duration_s=3.0)
    node = CameraNode(src, {"c": [Link("127.0.0.1", cloud_port)]}, codec).start()
    frames = []
    t_end = time.monotonic() + 9
    while time.monotonic() < t_end:
        f = disp.read(timeout_s=0.2)
        if f is not None:
            frames.append(f)
        elif node.wait(0) and frames:
            break
    node.stop()
    cam, cl, dst = node.stats(), cloud.stats()["c"], disp.stats()["c"]
    cloud.stop(), disp.close(), relay.close()
    errors = [
        (
            src.seq_of[f.capture_ns],
            float(np.abs(f.image.astype(np.int16) - expected_image(src.seq_of[f.capture_ns])).mean()),
        )
        for f in frames
    ]
    assert relay.dropped > 0 and dst["keyframe_requests"]["reasons"].get("loss", 0) >= 1
    n_bad, first_clean = _recovery_frames(errors)
    assert first_clean is not None and first_clean - DROP_SEQ <= 10, errors[DROP_SEQ - 2 : DROP_SEQ + 15]
    received = cl["keyframe_requests_received"][0]
    assert received["received"] >= 1 and received["honoured"] >= 1
    if transcode:  # the cloud's own encoder made the keyframe: no request went on to the camera
        assert cl["keyframe_requests_sent"]["reasons"].get("downstream", 0) == 0
    else:  # passed on upstream, and the camera made it
        assert cl["keyframe_requests_sent"]["reasons"].get("downstream", 0) >= 1
        assert cam["keyframe_requests"]["c"]["honoured"] >= 2  # the cloud's join + the display's loss
