"""Per-page flow control in the console server: a page that falls behind gets only what it can take.

The expected behaviour is the server's documented policy (teleview.console.server): a page whose oldest
unacknowledged chunk is older than BACKLOG_S skips each stream to its next key frame; a page that never acks is
bounded by its queue only; a page that catches up gets key frames asked for."""

from __future__ import annotations

import asyncio
import json
import time
from types import SimpleNamespace

import pytest

from teleview.console import server as srv
from teleview.console.protocol import HEADER, parse_ack, unpack_header
from teleview.transport.h264_encoder import EncodedChunk


class _Engine:
    def __init__(self):
        self.stats = {"cam": None, "view": None}
        self.producer = SimpleNamespace(augmentations={}, novel_views={})
        self.on_chunk = None
        self.key_requests: list[tuple[str | None, int]] = []
        self.low_tier = False

    def request_key_frame(self, stream=None, tier=0):
        self.key_requests.append((stream, tier))


def _client():
    return srv._Client(ws=None, queue=asyncio.Queue(maxsize=1000))


def _chunk(key: bool, n: int = 1000, t: int = 0) -> EncodedChunk:
    return EncodedChunk(b"\x00" * n, key, t, 2, 2)


def _drain(q: asyncio.Queue, text: list | None = None) -> list[dict]:
    """The chunks queued for a page (headers); text messages go to ``text`` when given."""
    out = []
    while not q.empty():
        m = q.get_nowait()
        if isinstance(m, str):
            if text is not None:
                text.append(json.loads(m))
            continue
        out.append(unpack_header(m))
    return out


def test_parse_ack_takes_only_the_exact_form():
    assert parse_ack('{"type": "ack", "bytes": 1234}') == 1234
    for bad in (
        '{"type": "ack", "bytes": -1}',
        '{"type": "ack", "bytes": 1.5}',
        '{"type": "ack", "bytes": true}',
        '{"type": "ack"}',
        '{"type": "ack", "bytes": 1, "x": 2}',
        "[1]",
        "{",
        '{"type": "ack", "bytes": 9007199254740992}',
    ):
        assert parse_ack(bad) is None, bad


def test_a_page_that_never_acks_gets_every_chunk():
    s = srv.ConsoleServer(_Engine())
    c = _client()
    s.clients.add(c)
    c.waiting_key.clear()
    for k in range(50):
        s._publish("cam", _chunk(k % 10 == 0))
    assert len(_drain(c.queue)) == 50 and c.skipped == 0


def test_a_page_behind_skips_to_the_next_key_frame_and_is_told_it_is_degraded(monkeypatch):
    now = [1000.0]
    monkeypatch.setattr(srv.time, "monotonic", lambda: now[0])
    s = srv.ConsoleServer(_Engine())
    c = _client()
    s.clients.add(c)
    c.waiting_key.clear()
    s._ack(c, '{"type": "ack", "bytes": 0}')  # the page speaks the flow-control protocol
    s._publish("cam", _chunk(True))
    s._publish("cam", _chunk(False))
    assert len(_drain(c.queue)) == 2
    now[0] += srv.BACKLOG_S + 0.05  # nothing acknowledged for longer than the bound: the page is behind
    s._publish("cam", _chunk(False))
    s._publish("view", _chunk(False))
    assert _drain(c.queue) == [] and c.skipped == 2 and c.waiting_key == {"cam", "view"}
    assert c.flow(now[0])["degraded"] is True
    # still behind past KEY_BACKLOG_S: even a key frame waits
    now[0] += srv.KEY_BACKLOG_S
    s._publish("cam", _chunk(True))
    assert _drain(c.queue) == [] and c.skipped == 3
    # the page catches up (acks everything): the skipped streams get key frames asked for, and resume at one
    s._ack(c, f'{{"type": "ack", "bytes": {c.sent_bytes}}}')
    assert set(s.engine.key_requests) == {("cam", 0), ("view", 0)}
    s._publish("cam", _chunk(False))
    assert _drain(c.queue) == []  # a delta frame of a waiting stream is never sent (it could not be decoded)
    s._publish("cam", _chunk(True))
    got = _drain(c.queue)
    assert len(got) == 1 and got[0]["key"] and "cam" not in c.waiting_key
    now[0] += srv.DEGRADED_HOLD_S + 0.1
    assert c.flow(now[0])["degraded"] is False


def test_backlog_counts_only_unacknowledged_bytes(monkeypatch):
    now = [50.0]
    monkeypatch.setattr(srv.time, "monotonic", lambda: now[0])
    s = srv.ConsoleServer(_Engine())
    c = _client()
    s.clients.add(c)
    c.waiting_key.clear()
    s._ack(c, '{"type": "ack", "bytes": 0}')
    for _ in range(3):
        s._publish("cam", _chunk(True, n=100))
        now[0] += 0.05
    size = 100 + HEADER.size
    assert c.sent_bytes == 3 * size and c.backlog_s(now[0]) == pytest.approx(0.15)
    s._ack(c, f'{{"type": "ack", "bytes": {size}}}')
    assert c.backlog_s(now[0]) == pytest.approx(0.10)
    s._ack(c, f'{{"type": "ack", "bytes": {10 * size}}}')  # more than was sent: capped
    assert c.acked_bytes == c.sent_bytes and c.backlog_s(now[0]) == 0.0
    assert time.monotonic() == now[0]


def test_a_page_behind_for_long_moves_to_the_low_tier_and_back(monkeypatch):
    now = [0.0]
    monkeypatch.setattr(srv.time, "monotonic", lambda: now[0])
    s = srv.ConsoleServer(_Engine())
    c = _client()
    s.clients.add(c)
    c.waiting_key.clear()
    s._ack(c, '{"type": "ack", "bytes": 0}')
    s._publish("cam", _chunk(True))
    text: list = []
    _drain(c.queue)
    # behind (nothing acknowledged) for longer than DOWNGRADE_S: the page is moved to the low tier and told so
    t = 0.0
    while c.tier == 0 and t < 3 * srv.DOWNGRADE_S:
        t += 0.04
        now[0] = t
        s._publish("cam", _chunk(False))
    assert c.tier == 1 and s.engine.low_tier and 1.0 <= t <= srv.DOWNGRADE_S + srv.BACKLOG_S + 0.1
    assert not s.engine.full_tier  # no page takes the full streams: they are not encoded
    other = _client()
    s.clients.add(other)
    s._tiers_changed()
    assert s.engine.full_tier and s.engine.low_tier  # a second page on the full tier: both are encoded
    s.clients.discard(other)
    s._tiers_changed()
    assert not s.engine.full_tier
    assert ("cam", 1) in s.engine.key_requests or (None, 1) in s.engine.key_requests
    _drain(c.queue, text)
    assert {"type": "tier", "tier": 1} in text
    s._ack(c, f'{{"type": "ack", "bytes": {c.sent_bytes}}}')  # caught up
    s._publish("cam", _chunk(True))  # the full tier's chunks no longer go to it
    s._publish(
        "cam", _chunk(False), 1
    )  # the low tier's delta before its first key frame: not decodable, not sent
    assert _drain(c.queue) == []
    s._publish("cam", _chunk(True), 1)
    assert [h["key"] for h in _drain(c.queue)] == [True]
    # keeping up on the low tier for UPGRADE_S: it tries the full tier again
    for _ in range(3):
        now[0] += srv.UPGRADE_S / 2
        s._ack(c, f'{{"type": "ack", "bytes": {c.sent_bytes}}}')
        s._publish("cam", _chunk(False), 1)
    assert c.tier == 0 and not s.engine.low_tier and s.engine.full_tier
