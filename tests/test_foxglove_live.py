"""Live Foxglove (`--foxglove PORT`): what a client speaking the Foxglove WebSocket protocol receives.

The client here is written from the protocol (foxglove/ws-protocol docs/spec.md), on aiohttp, not with the SDK
that serves it: JSON ``serverInfo`` and ``advertise`` come in, it sends ``{"op": "subscribe", ...}``, and binary
``messageData`` frames come back (opcode 0x01, u32 subscription id, u64 log time in ns, the payload). Payloads
are decoded with the schema the server advertises (a protobuf FileDescriptorSet, or JSON). The SDK (0.30) names
the protocol ``foxglove.sdk.v1``: the ``foxglove.websocket.v1`` protocol renamed, the same messages.

The oracles: the chunks, scans and rig published (the bridge alone), and the simulator's configured camera and
lidar rates (end to end, `teleview console --foxglove 0` in its own process).
"""

from __future__ import annotations

import asyncio
import base64
import json
import os
import queue
import re
import signal
import socket
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from types import SimpleNamespace

import aiohttp
import numpy as np
import psutil
import pytest
from typer.testing import CliRunner

from teleview.sensors import Scan
from teleview.sim import SimConfig
from teleview.sim.scene import build_rig
from teleview.transport.foxglove_live import STATS_TOPIC, FoxgloveListenError, FoxgloveLive
from teleview.transport.h264_encoder import EncodedChunk

pytest.importorskip("foxglove", reason="needs teleview's foxglove extra (foxglove-sdk)")

SUBPROTOCOL = "foxglove.sdk.v1"
OP_MESSAGE_DATA = 0x01
T0_NS = 1_750_000_000_000_000_000  # a wall-clock time in 2025


# -- a Foxglove WebSocket client ---------------------------------------------------------------------------------
@dataclass
class Received:
    topic: str
    log_time_ns: int
    payload: bytes
    arrived_s: float  # time.monotonic() at arrival


def _message_class(channel: dict):
    """The protobuf class of an advertised channel, built from its schema (base64 FileDescriptorSet)."""
    from google.protobuf import descriptor_pb2, descriptor_pool, message_factory

    fds = descriptor_pb2.FileDescriptorSet.FromString(base64.b64decode(channel["schema"]))
    pool = descriptor_pool.DescriptorPool()
    pending = list(fds.file)
    while pending:  # dependencies first, in whatever order the set lists them
        for fd in list(pending):
            if all(any(f.name == d for f in fds.file if f not in pending) for d in fd.dependency):
                pool.Add(fd)
                pending.remove(fd)
    return message_factory.GetMessageClass(pool.FindMessageTypeByName(channel["schemaName"]))


class FoxgloveClient:
    """Connects, reads the server's info and channels, subscribes, and collects messageData frames."""

    def __init__(self, url: str):
        self.url = url
        self.server_info: dict | None = None
        self.channels: dict[str, dict] = {}  # topic -> advertised channel
        self._by_subscription: dict[int, str] = {}
        self._classes: dict[str, type] = {}
        self.received: list[Received] = []
        self.closed = False

    async def __aenter__(self) -> FoxgloveClient:
        self._session = aiohttp.ClientSession()
        self.ws = await self._session.ws_connect(self.url, protocols=[SUBPROTOCOL], autoping=True)
        assert self.ws.protocol == SUBPROTOCOL
        return self

    async def __aexit__(self, *exc) -> None:
        await self.ws.close()
        await self._session.close()

    def _handle(self, msg) -> None:
        if msg.type == aiohttp.WSMsgType.TEXT:
            body = json.loads(msg.data)
            if body["op"] == "serverInfo":
                self.server_info = body
            elif body["op"] == "advertise":
                for ch in body["channels"]:
                    self.channels[ch["topic"]] = ch
            elif body["op"] == "unadvertise":
                gone = set(body["channelIds"])
                self.channels = {t: c for t, c in self.channels.items() if c["id"] not in gone}
        elif msg.type == aiohttp.WSMsgType.BINARY:
            data = msg.data
            assert data[0] == OP_MESSAGE_DATA, f"unexpected binary opcode {data[0]:#x}"
            sub = int.from_bytes(data[1:5], "little")
            log_time_ns = int.from_bytes(data[5:13], "little")
            self.received.append(
                Received(self._by_subscription[sub], log_time_ns, data[13:], time.monotonic())
            )
        elif msg.type in (aiohttp.WSMsgType.CLOSE, aiohttp.WSMsgType.CLOSED, aiohttp.WSMsgType.ERROR):
            self.closed = True

    async def pump(self, seconds: float, until=None) -> None:
        """Read for ``seconds``, or until ``until()`` is true or the server closes."""
        deadline = time.monotonic() + seconds
        while not self.closed and not (until is not None and until()):
            left = deadline - time.monotonic()
            if left <= 0:
                return
            try:
                msg = await self.ws.receive(timeout=min(left, 0.2))
            except TimeoutError:
                continue
            self._handle(msg)

    async def handshake(self, topics=(), timeout_s: float = 5.0) -> None:
        """Wait for serverInfo and the advertisement of every topic in ``topics``."""
        await self.pump(
            timeout_s, until=lambda: self.server_info is not None and set(topics) <= set(self.channels)
        )
        assert self.server_info is not None, "no serverInfo"
        assert set(topics) <= set(self.channels), f"not advertised: {set(topics) - set(self.channels)}"

    async def subscribe(self, topics) -> None:
        subs = []
        for topic in topics:
            sid = len(self._by_subscription) + 1
            self._by_subscription[sid] = topic
            subs.append({"id": sid, "channelId": self.channels[topic]["id"]})
        await self.ws.send_str(json.dumps({"op": "subscribe", "subscriptions": subs}))

    def on(self, topic: str) -> list[Received]:
        return [r for r in self.received if r.topic == topic]

    def decode(self, r: Received):
        ch = self.channels[r.topic]
        if ch["encoding"] == "json":
            return json.loads(r.payload)
        assert ch["encoding"] == "protobuf" and ch["schemaEncoding"] == "protobuf", ch
        if r.topic not in self._classes:
            self._classes[r.topic] = _message_class(ch)
        return self._classes[r.topic].FromString(r.payload)


def _t_ns(stamp) -> int:
    return stamp.seconds * 1_000_000_000 + stamp.nanos


def _matrix(tf) -> np.ndarray:
    """parent_from_child from a FrameTransform, by the quaternion formula written out (not scipy's)."""
    x, y, z, w = tf.rotation.x, tf.rotation.y, tf.rotation.z, tf.rotation.w
    m = np.eye(4)
    m[:3, :3] = [
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ]
    m[:3, 3] = tf.translation.x, tf.translation.y, tf.translation.z
    return m


def _points(cloud) -> np.ndarray:
    """A PointCloud's points as a structured array, from its own field list."""
    numeric = {7: "<f4", 8: "<f8"}
    dtype = np.dtype(
        {
            "names": [f.name for f in cloud.fields],
            "formats": [numeric[f.type] for f in cloud.fields],
            "offsets": [f.offset for f in cloud.fields],
            "itemsize": cloud.point_stride,
        }
    )
    return np.frombuffer(cloud.data, dtype)


def _listening(pid: int) -> list[tuple[str, int]]:
    """(address, port) of every listening TCP socket of process ``pid``."""
    return [
        (c.laddr.ip, c.laddr.port)
        for c in psutil.Process(pid).net_connections(kind="inet")
        if c.type == socket.SOCK_STREAM and c.status == psutil.CONN_LISTEN
    ]


@pytest.fixture(scope="module")
def rig():
    return build_rig(SimConfig())


def _chunk(i: int, key: bool = False) -> EncodedChunk:
    nal = b"\x67" if key else b"\x41"  # SPS first on a key frame, a non-IDR slice otherwise
    return EncodedChunk(
        b"\x00\x00\x00\x01" + nal + bytes([i]) * (20 + i), key, T0_NS + i * 40_000_000, 320, 180
    )


# -- the bridge alone --------------------------------------------------------------------------------------------
def test_published_video_scans_frames_and_stats_arrive_as_published(rig, rng):
    streams = ["cam_a", "cam_b", "augmented"]
    snapshot = {"streams": [{"name": "cam_a", "rate_hz": 25.0}], "scans": 3, "latency_ms": float("nan")}
    points = rng.uniform(-20, 20, (500, 3)).astype(np.float32)
    intensity = rng.uniform(0, 1, 500).astype(np.float32)
    scan = Scan(points, "lidar", capture_ns=123, seq=7, intensity=intensity)
    chunks = {
        "cam_a": [_chunk(0, key=True), _chunk(1), _chunk(2)],
        "cam_b": [_chunk(3, True)],
        "augmented": [_chunk(4, True)],
    }
    scan_ns = T0_NS + 50_000_000

    def after(client, t_ns):  # the stats messages sent after t_ns (their log time is when they were sent)
        return [r for r in client.on(STATS_TOPIC) if r.log_time_ns > t_ns]

    async def main():
        with FoxgloveLive(rig, streams, port=0, stats=lambda: snapshot, tick_s=0.2) as live:
            async with FoxgloveClient(live.url) as client:
                topics = [
                    "/cam_a/video",
                    "/cam_b/video",
                    "/augmented/video",
                    "/lidar/points",
                    STATS_TOPIC,
                    "/tf",
                ]
                await client.handshake(topics)
                # watch only: no client publishing, services or parameters
                assert client.server_info["capabilities"] == []
                schemas = {
                    t: (client.channels[t]["encoding"], client.channels[t]["schemaName"]) for t in topics
                }
                assert schemas == {
                    "/cam_a/video": ("protobuf", "foxglove.CompressedVideo"),
                    "/cam_b/video": ("protobuf", "foxglove.CompressedVideo"),
                    "/augmented/video": ("protobuf", "foxglove.CompressedVideo"),
                    "/lidar/points": ("protobuf", "foxglove.PointCloud"),
                    STATS_TOPIC: ("json", schemas[STATS_TOPIC][1]),
                    "/tf": ("protobuf", "foxglove.FrameTransforms"),
                }
                await client.subscribe(topics)  # /tf last: its latched copy says the subscriptions are in
                await client.pump(5, until=lambda: client.on("/tf"))
                sent = [live.publish_chunk(s, c) for s, cs in chunks.items() for c in cs]
                sent.append(live.publish_scan(scan, capture_ns=scan_ns))
                assert all(sent)
                published_ns = time.time_ns()
                await client.pump(5, until=lambda: client.on("/lidar/points") and after(client, published_ns))
                return client, live.counts(), published_ns

    client, counts, published_ns = asyncio.run(main())
    for stream, published in chunks.items():
        got = client.on(f"/{stream}/video")
        assert [r.log_time_ns for r in got] == [c.capture_ns for c in published]
        for r, c in zip(got, published, strict=True):
            video = client.decode(r)
            assert (video.data, video.format, video.frame_id, _t_ns(video.timestamp)) == (
                c.data,
                "h264",
                stream,
                c.capture_ns,
            )
    (cloud_msg,) = client.on("/lidar/points")
    cloud = client.decode(cloud_msg)
    assert (cloud.frame_id, _t_ns(cloud.timestamp), cloud_msg.log_time_ns) == ("lidar", scan_ns, scan_ns)
    assert (cloud.pose.orientation.w, cloud.pose.position.x) == (1.0, 0.0)  # in the lidar frame itself
    # the recordings' encoding: x y z intensity float32 (7), each point's time after the timestamp float64 (8)
    assert [(f.name, f.offset, f.type) for f in cloud.fields] == [
        *((n, 4 * i, 7) for i, n in enumerate("x y z intensity".split())),
        ("time_offset_ns", 16, 8),
    ]
    decoded = _points(cloud)
    np.testing.assert_array_equal(np.stack([decoded["x"], decoded["y"], decoded["z"]], axis=1), points)
    np.testing.assert_array_equal(decoded["intensity"], intensity)
    np.testing.assert_array_equal(decoded["time_offset_ns"], scan.time_ns - scan.capture_ns)
    frames = client.decode(client.on("/tf")[0])
    by_child = {t.child_frame_id: t for t in frames.transforms}
    assert set(by_child) == {"cam_a", "cam_b", "lidar"} and {
        t.parent_frame_id for t in frames.transforms
    } == {"rig"}
    for name, spec in rig.cameras.items():
        np.testing.assert_allclose(_matrix(by_child[name]), spec.rig_from_camera, atol=1e-12)
    np.testing.assert_allclose(_matrix(by_child["lidar"]), rig.lidars["lidar"].rig_from_lidar, atol=1e-12)
    assert after(client, published_ns), "no stats sent after the samples"
    stats = client.decode(after(client, published_ns)[0])
    assert stats["scans"] == 3 and stats["streams"] == snapshot["streams"]
    assert stats["latency_ms"] is None  # NaN is not JSON: sent as null
    assert stats["foxglove"]["published"]["/cam_a/video"] == 3
    assert counts["bad"] == {}


def test_a_late_subscriber_gets_the_frames_at_once_and_a_key_frame_request(rig):
    """/tf is sent as a client subscribes (as if latched), not only at the next periodic send (here a minute
    away); subscribing to a video asks for a key frame on that stream."""
    asked: list[str] = []

    async def main():
        with FoxgloveLive(
            rig, ["cam_a", "cam_b"], port=0, tick_s=60.0, on_video_subscribe=asked.append
        ) as live:
            await asyncio.sleep(0.5)  # the start-up send is long over
            async with FoxgloveClient(live.url) as client:
                await client.handshake(["/tf", "/cam_b/video"])
                t0 = time.monotonic()
                await client.subscribe(["/tf", "/cam_b/video"])
                await client.pump(3, until=lambda: client.on("/tf"))
                return client, time.monotonic() - t0

    client, waited_s = asyncio.run(main())
    assert len(client.on("/tf")) == 1 and waited_s < 2.0
    frames = client.decode(client.on("/tf")[0])
    assert {t.child_frame_id for t in frames.transforms} == set(rig.cameras) | set(rig.lidars)
    assert asked == ["cam_b"]


def test_bad_samples_are_counted_and_dropped_and_the_streams_go_on(rig):
    calls = {"n": 0}

    def flaky_stats():
        calls["n"] += 1
        if calls["n"] == 1:
            raise RuntimeError("the stats are not ready")
        return {"scans": calls["n"]}

    async def main():
        with FoxgloveLive(rig, ["cam_a"], port=0, stats=flaky_stats, tick_s=0.2) as live:
            async with FoxgloveClient(live.url) as client:
                topics = ["/cam_a/video", "/lidar/points", STATS_TOPIC, "/tf"]
                await client.handshake(topics)
                await client.subscribe(topics)
                await client.pump(5, until=lambda: client.on("/tf"))
                bad = [
                    live.publish_chunk("cam_a", None),
                    live.publish_chunk("cam_a", EncodedChunk(b"", True, T0_NS, 320, 180)),
                    live.publish_chunk("cam_a", EncodedChunk(b"\x00\x00\x00\x01\x65", True, -1, 320, 180)),
                    live.publish_scan(
                        SimpleNamespace(lidar="lidar", points=np.zeros((4, 2)), capture_ns=T0_NS)
                    ),
                    live.publish_scan(
                        SimpleNamespace(
                            lidar="lidar", points=np.zeros((4, 3)), intensity=np.zeros(3), capture_ns=T0_NS
                        )
                    ),
                ]
                good = live.publish_chunk("cam_a", _chunk(9, key=True))
                await client.pump(5, until=lambda: client.on("/cam_a/video") and client.on(STATS_TOPIC))
                return client, bad, good, live.counts()

    client, bad, good, counts = asyncio.run(main())
    assert bad == [False] * 5 and good
    assert [client.decode(r).data for r in client.on("/cam_a/video")] == [_chunk(9, key=True).data]
    assert counts["bad"] == {"/cam_a/video": 3, "/lidar/points": 2, STATS_TOPIC: 1}
    assert client.decode(client.on(STATS_TOPIC)[0])["scans"] >= 2  # the ticker went on after the failure


def test_port_zero_picks_a_free_port_on_loopback_and_a_taken_port_is_one_line(rig):
    with FoxgloveLive(rig, port=0) as live:
        assert live.port > 0 and live.url == f"ws://127.0.0.1:{live.port}"
        assert {ip for ip, port in _listening(os.getpid()) if port == live.port} == {"127.0.0.1"}
        with pytest.raises(FoxgloveListenError) as err:
            FoxgloveLive(rig, port=live.port)
    assert str(err.value) == (
        f"cannot listen on 127.0.0.1:{live.port} for Foxglove: Address already in use "
        "(another program uses the port: pass another --foxglove port)"
    )


def test_close_disconnects_clients_stops_sending_and_frees_the_port(rig):
    async def main():
        live = FoxgloveLive(rig, ["cam_a"], port=0, tick_s=0.1)
        async with FoxgloveClient(live.url) as client:
            await client.handshake(["/tf"])
            await client.subscribe(["/tf"])
            await client.pump(3, until=lambda: client.on("/tf"))
            live.close()
            await client.pump(3)  # until the server closes the connection
            return live, client

    live, client = asyncio.run(main())
    assert client.closed
    assert not live._ticker.is_alive()
    assert not live.publish_chunk("cam_a", _chunk(0, True)) and not live.publish_transforms()
    live.close()  # twice is harmless
    with FoxgloveLive(rig, port=live.port) as again:
        assert again.port == live.port


def test_foxglove_needs_the_extra_and_the_live_console(monkeypatch):
    """With --headless the option would do nothing, so it is refused; without the SDK the command says which
    extra to install, before it opens any source."""
    from teleview.cli import main as cli_main

    r = CliRunner().invoke(cli_main.app, ["console", "--foxglove", "0", "--headless"])
    assert (r.exit_code, r.stderr) == (
        2,
        "error: --foxglove serves the live console; --headless writes files instead: use one or the other\n",
    )
    monkeypatch.setitem(sys.modules, "foxglove", None)  # `import foxglove` fails as if not installed
    opened = []
    monkeypatch.setattr("teleview.cli.sources_cmd._open", lambda *a, **k: opened.append(a))
    r = CliRunner().invoke(cli_main.app, ["console", "--foxglove", "0", "--duration", "1"])
    assert (r.exit_code, r.stderr) == (
        2,
        "error: this needs teleview's optional part 'foxglove' (foxglove is not installed): "
        "pip install 'teleview[foxglove]'\n",
    )
    assert opened == []


# -- end to end: `teleview console --foxglove 0` -----------------------------------------------------------------
FPS = 10.0  # the simulated cameras' rate (the oracle for the cameras' receive rate)
LIDAR_HZ = 10.0  # the simulated lidar's default sweep rate
TOLERANCE = 0.2  # the receive rate within 20 % of the source's: a loaded two-core machine
WARM_UP_S = 1.0  # the first second after subscribing is not measured (encoders and views starting)
MEASURE_S = 5.0


def _rate_hz(times_ns: list[int]) -> float:
    if len(times_ns) < 3 or times_ns[-1] <= times_ns[0]:
        return 0.0
    return (len(times_ns) - 1) / ((times_ns[-1] - times_ns[0]) / 1e9)


def _has_sps(annex_b: bytes) -> bool:
    return any(
        annex_b[m.end()] & 0x1F == 7 for m in re.finditer(b"\x00\x00\x01", annex_b) if m.end() < len(annex_b)
    )


def _read_lines(stream, into: queue.Queue) -> None:
    for line in stream:
        into.put(line)


@pytest.mark.slow
def test_console_serves_every_stream_to_a_foxglove_client_at_the_source_rate(rig, capsys):
    spec = f"sim:width=320,height=180,columns=256,fps={FPS:g}"
    cmd = [sys.executable, "-m", "teleview.cli.main", "console", "--source", spec, "--duration", "60"]
    cmd += ["--port", "0", "--foxglove", "0"]
    proc = subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    lines: queue.Queue = queue.Queue()
    threading.Thread(target=_read_lines, args=(proc.stdout, lines), daemon=True).start()
    try:
        url, printed, deadline = None, [], time.monotonic() + 90  # a first run compiles numba kernels
        while url is None and time.monotonic() < deadline and proc.poll() is None:
            try:
                printed.append(lines.get(timeout=0.5))
            except queue.Empty:
                continue
            found = re.search(
                r"Foxglove at (ws://127\.0\.0\.1:(\d+))  \(Foxglove app: Open connection", printed[-1]
            )
            url = found.group(1) if found else None
        assert url, (
            f"no Foxglove URL printed: {printed} {proc.stderr.read() if proc.poll() is not None else ''}"
        )
        assert printed[0].startswith("teleview console at http://127.0.0.1:")  # the console's own URL first
        listening = _listening(proc.pid)
        assert {ip for ip, _ in listening} == {"127.0.0.1"}, listening
        assert int(url.rpartition(":")[2]) in {port for _, port in listening}

        async def main():
            async with FoxgloveClient(url) as client:
                await client.handshake(["/cam_a/video", "/cam_b/video", "/lidar/points", "/tf", STATS_TOPIC])
                await client.subscribe(sorted(client.channels))
                t0 = time.monotonic()
                await client.pump(WARM_UP_S + MEASURE_S)
                return client, t0

        client, t0 = asyncio.run(main())
    finally:
        proc.send_signal(signal.SIGINT)
        try:
            rc = proc.wait(timeout=30)
        except subprocess.TimeoutExpired:
            proc.kill()
            rc = proc.wait()
    assert rc == 0, proc.stderr.read()

    stats = [client.decode(r) for r in client.on(STATS_TOPIC)]
    assert len(stats) >= MEASURE_S - 1  # once a second
    console_streams = {s["name"]: s["kind"] for s in stats[-1]["streams"]}
    cameras = {n for n, k in console_streams.items() if k == "camera"}
    views = {n for n, k in console_streams.items() if k == "view"}
    assert cameras == set(rig.cameras) and {"augmented", "novel_behind", "novel_between", "depth"} <= views

    measured = {}
    for stream in sorted(cameras | views):
        got = client.on(f"/{stream}/video")
        assert got, f"nothing on /{stream}/video"
        decoded = [client.decode(r) for r in got]
        assert all(v.format == "h264" and v.frame_id == stream for v in decoded)
        assert all(_t_ns(v.timestamp) == r.log_time_ns for v, r in zip(decoded, got, strict=True))
        assert any(_has_sps(v.data) for v in decoded), f"/{stream}/video: no key frame with its SPS"
        times = [r.log_time_ns for r in got if r.arrived_s > t0 + WARM_UP_S]
        assert len(set(times)) == len(times), f"/{stream}/video: an access unit twice"
        measured[stream] = _rate_hz(times)
    clouds = client.on("/lidar/points")
    measured["lidar"] = _rate_hz([r.log_time_ns for r in clouds if r.arrived_s > t0 + WARM_UP_S])
    measured["tf"] = len(client.on("/tf")) / (WARM_UP_S + MEASURE_S)
    measured["stats"] = len(stats) / (WARM_UP_S + MEASURE_S)
    with capsys.disabled():
        print("\nreceive rates (Hz):", json.dumps({k: round(v, 2) for k, v in measured.items()}))

    for camera in cameras:
        assert abs(measured[camera] - FPS) <= TOLERANCE * FPS, (camera, measured)
    assert abs(measured["lidar"] - LIDAR_HZ) <= TOLERANCE * LIDAR_HZ, measured
    cloud = client.decode(clouds[-1])
    names = [f.name for f in cloud.fields]
    assert cloud.frame_id == "lidar" and names == [
        "x",
        "y",
        "z",
        "intensity",
        "time_offset_ns",
        "beam",
        "column",
    ]
    assert 0 < len(cloud.data) // cloud.point_stride <= 64 * 256
    frames = client.decode(client.on("/tf")[0])
    assert {t.child_frame_id for t in frames.transforms} == set(rig.cameras) | set(rig.lidars)
