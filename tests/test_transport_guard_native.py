"""The C RTP gate ``tvrtpguard`` (src/teleview/transport/native, built by ``make native``) against its oracle, the
Python rules of ``RtpGuard.check``: the same packets pass, the same are dropped, with the same reasons counted.

Packets go through a real pipeline (appsrc ! tvrtpguard ! appsink) and, over loopback UDP, through a display
node's receiver, where the gate must also report the address the stream comes from."""

from __future__ import annotations

import random
import socket
import time

import pytest

pytest.importorskip("gi")

from test_transport_guard import _Pad, rtp  # noqa: E402  (the hand-built RFC 3550 packets)

from teleview.transport.gst import NATIVE_DIR, element_available, init  # noqa: E402
from teleview.transport.guard import REASONS, NativeRtpGuard, RtpGuard  # noqa: E402
from teleview.transport.pipelines import Link, receiver_src_desc  # noqa: E402


def test_native_gate_is_built_by_make_setup():
    # make setup builds it; without it every receiver falls back to the slower Python probe, silently
    assert any(NATIVE_DIR.glob("libgst*.so")), f"no plugin in {NATIVE_DIR}: run `make native`"
    assert element_available("tvrtpguard")
    assert "tvrtpguard name=guard" in receiver_src_desc(Link("127.0.0.1", 5000))
    assert "tvrtpguard" not in receiver_src_desc(Link("127.0.0.1", 5000), guard=False)


def _packets(rng: random.Random) -> list[bytes]:
    """Good packets of two senders and every kind of bad one, shuffled."""
    out = []
    for i in range(300):
        kind = rng.random()
        if kind < 0.5:
            out.append(rtp(seq=i))
        elif kind < 0.6:
            out.append(rtp(ssrc=0xDEADBEEF, seq=i))
        elif kind < 0.7:
            out.append(rtp(pt=rng.choice([0, 8, 97, 127]), seq=i))
        elif kind < 0.8:  # CSRCs announced but missing
            cc = rng.randint(1, 15)
            out.append(rtp(cc=cc, seq=i)[: 12 + rng.randint(0, 4 * cc)])
        elif kind < 0.9:  # short
            out.append(rtp(seq=i)[: rng.randint(1, 12)])
        else:  # not RTP: random bytes with the version bits forced off 2
            b = bytearray(rng.randbytes(rng.randint(1, 60)))
            b[0] = (b[0] & 0x3F) | rng.choice([0x00, 0x40, 0xC0])
            out.append(bytes(b))
    return out


def test_native_gate_drops_and_counts_what_the_python_rules_drop():
    Gst = init()
    from gi.repository import GstApp  # noqa: F401

    if not element_available("tvrtpguard"):
        pytest.fail("tvrtpguard is not built: run `make native`")
    pipe = Gst.parse_launch(
        "appsrc name=src is-live=false format=bytes caps=application/x-rtp ! tvrtpguard name=guard "
        "! appsink name=sink sync=false emit-signals=false max-buffers=0 drop=false"
    )
    gate = NativeRtpGuard(pipe.get_by_name("guard"), switch_after_s=3600)  # no sender switch within the test
    oracle = RtpGuard(_Pad(), switch_after_s=3600)
    src, sink = pipe.get_by_name("src"), pipe.get_by_name("sink")
    pipe.set_state(Gst.State.PLAYING)
    packets = _packets(random.Random(7))
    want = []
    try:
        for p in packets:
            reason = oracle.check(p[:12], len(p))
            if reason is None:
                want.append(p)
            else:
                oracle.counts[reason] += 1
            src.emit("push-buffer", Gst.Buffer.new_wrapped(p))
        src.emit("end-of-stream")
        got = []
        while True:
            s = sink.emit("try-pull-sample", 2 * Gst.SECOND)
            if s is None:
                break
            b = s.get_buffer()
            got.append(b.extract_dup(0, b.get_size()))
    finally:
        pipe.set_state(Gst.State.NULL)
    assert got == want  # the same packets pass, in order
    assert gate.counts == oracle.counts
    assert all(gate.counts[k] > 0 for k in REASONS)  # every reason was exercised
    assert gate.passed == len(want)
    assert gate.ssrc == oracle.ssrc == 0x11223344
    assert gate.sender is None  # appsrc buffers carry no network address


def test_native_gate_follows_a_restarted_sender_after_its_silence():
    Gst = init()
    pipe = Gst.parse_launch(
        "appsrc name=src is-live=false format=bytes caps=application/x-rtp ! tvrtpguard name=guard "
        "! fakesink sync=false"
    )
    gate = NativeRtpGuard(pipe.get_by_name("guard"), switch_after_s=0.2)
    src = pipe.get_by_name("src")
    pipe.set_state(Gst.State.PLAYING)
    try:
        src.emit("push-buffer", Gst.Buffer.new_wrapped(rtp()))
        src.emit("push-buffer", Gst.Buffer.new_wrapped(rtp(ssrc=0xDEADBEEF)))  # the current sender is alive
        _wait(lambda: gate.counts["foreign_ssrc"] == 1)
        t0 = time.monotonic_ns()
        time.sleep(0.25)
        src.emit("push-buffer", Gst.Buffer.new_wrapped(rtp(ssrc=0xDEADBEEF)))  # silent long enough: followed
        _wait(lambda: gate.ssrc == 0xDEADBEEF)
        assert gate.counts["ssrc_changes"] == 1
        # locked_ns is on Python's monotonic clock (keyframes.py compares them)
        assert t0 < gate.locked_ns <= time.monotonic_ns()
    finally:
        pipe.set_state(Gst.State.NULL)


def test_native_gate_in_a_udp_receiver_names_the_sender_and_counts_garbage():
    Gst = init()
    probe = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    probe.bind(("127.0.0.1", 0))
    port = probe.getsockname()[1]
    probe.close()
    pipe = Gst.parse_launch(receiver_src_desc(Link("127.0.0.1", port)) + " ! fakesink sync=false")
    gate = RtpGuard.on(pipe)
    assert isinstance(gate, NativeRtpGuard)
    pipe.set_state(Gst.State.PLAYING)
    tx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    tx.bind(("127.0.0.1", 0))
    try:
        time.sleep(0.2)
        for i in range(5):
            tx.sendto(rtp(seq=i, payload=b"\x65" + b"\x00" * 40), ("127.0.0.1", port))
            tx.sendto(b"\x00garbage", ("127.0.0.1", port))
        _wait(lambda: gate.counts["not_rtp"] == 5 and gate.passed == 5)
        assert gate.sender == tx.getsockname()
    finally:
        tx.close()
        pipe.set_state(Gst.State.NULL)


def _wait(cond, timeout_s: float = 3.0) -> None:
    t = time.monotonic() + timeout_s
    while not cond():
        if time.monotonic() > t:
            raise AssertionError("condition not reached")
        time.sleep(0.01)
