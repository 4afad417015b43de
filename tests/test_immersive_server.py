"""The immersive server over a real WebSocket (aiohttp client, the real engine, encoder and task): bad control
messages are rejected and counted, the dead-man stops the vehicle 500 ms after the last command, three.js is
served locally, and non-loopback binds need a token."""

from __future__ import annotations

import asyncio
import json
import time

import aiohttp
import pytest
import raw_ws

from teleview.console.immersive_app import THREE_MODULE, make_immersive


async def _serve(**kw):
    server = make_immersive(width=96, height=54, rate_hz=20, port=0, **kw)
    url = await server.start()
    return server, url


async def _hello(ws) -> dict:
    while True:
        msg = await ws.receive(timeout=30)
        if msg.type == aiohttp.WSMsgType.TEXT and json.loads(msg.data)["type"] == "hello":
            return json.loads(msg.data)


async def _next_text(ws, kind: str, timeout_s: float = 10.0) -> dict:
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        msg = await ws.receive(timeout=timeout_s)
        if msg.type == aiohttp.WSMsgType.TEXT:
            body = json.loads(msg.data)
            if body["type"] == kind:
                return body
    raise AssertionError(f"no {kind} message within {timeout_s} s")


def test_bad_controls_are_rejected_counted_and_the_deadman_stops_the_vehicle():
    async def main():
        server, url = await _serve()
        try:
            async with aiohttp.ClientSession() as http, http.ws_connect(url + "ws") as ws:
                hello = await _hello(ws)
                assert [s["name"] for s in hello["streams"]] == ["stereo"]
                assert set(hello["task"]["viewpoints"]) == {"overhead", "ground"}
                assert hello["task"]["viewpoints"]["ground"]["baseline_m"] == pytest.approx(0.063)
                bad = [
                    "{",
                    '{"type": "drive", "seq": 1, "throttle": 3, "steer": 0}',
                    '{"type": "drive", "seq": 1, "throttle": 0}',
                    '{"type": "viewpoint", "name": "satellite"}',
                ]
                for text in bad:
                    await ws.send_str(text)
                    err = await _next_text(ws, "error")
                    assert err["message"]
                await ws.send_bytes(b"\x00\x01")
                await _next_text(ws, "error")
                assert server.control_errors == len(bad) + 1
                assert server.task.state.x_m == 0.0  # nothing valid arrived: the vehicle never moved
                # drive at 20 Hz for 0.6 s: the vehicle moves forward
                for seq in range(12):
                    await ws.send_str(
                        json.dumps({"type": "drive", "seq": seq, "throttle": 1.0, "steer": 0.0})
                    )
                    await asyncio.sleep(0.05)
                last_sent = time.monotonic()
                x_at_last = server.task.state.x_m
                assert x_at_last > 0.1
                # go quiet: within 0.5 s plus one frame period the vehicle must stop, and then stay put
                await asyncio.sleep(0.5 + 0.3)
                stopped = server.task.state
                assert stopped.speed_m_s == 0.0
                assert server.task.deadman.trips >= 1  # (a stall of a loaded machine may add one mid-drive)
                # it rolled on for at most the timeout (plus one tick) at top speed after the last command
                assert stopped.x_m - x_at_last <= 0.8 * (time.monotonic() - last_sent)
                await asyncio.sleep(0.3)
                assert server.task.state.x_m == stopped.x_m
                # the frame messages carry the state the page draws; the video chunks follow them
                stopped_ns = time.time_ns()
                frame = await _next_text(ws, "frame")
                while frame["t_ns"] < stopped_ns:  # skip what was buffered while the test slept
                    frame = await _next_text(ws, "frame")
                assert frame["vehicle"]["x_m"] == pytest.approx(stopped.x_m)
                assert frame["applied_seq"] == 11 and frame["anchors"] is not None
                snap = server.snapshot()
                assert snap["control_errors"] == len(bad) + 1
                assert snap["task"]["control_accepted"]["drive"] == 12
        finally:
            await server.stop()

    asyncio.run(main())


def test_three_js_is_served_from_node_modules_and_static_paths_are_confined():
    async def main():
        server, url = await _serve()
        try:
            async with aiohttp.ClientSession() as http:
                async with http.get(url) as r:
                    assert r.status == 200 and "immersive.js" in await r.text()
                async with http.get(url + "static/vendor/three.module.js") as r:
                    if THREE_MODULE.is_file():
                        body = await r.read()
                        assert r.status == 200 and r.content_type == "text/javascript"
                        assert body == THREE_MODULE.read_bytes()
                    else:  # not installed: a 404 that says how to install it
                        assert r.status == 404 and "make node" in await r.text()
            # sent as written (aiohttp's client would normalise the path before the server saw it)
            for path in (
                "/static/../immersive_app.py",
                "/static/%2e%2e/immersive_app.py",
                "/static/..%2fserver.py",
            ):
                status, body = await asyncio.to_thread(raw_ws.get, server.port, path)
                assert status == 404 and b"import" not in body, path
        finally:
            await server.stop()

    asyncio.run(main())


def test_non_loopback_bind_needs_a_token():
    with pytest.raises(ValueError, match="requires a token"):
        make_immersive(host="0.0.0.0", port=0)
