"""Metadata over Zenoh: the wire format against the published Foxglove schema and plain JSON (decoded here with
the schema's own protobuf classes and the json module, not with teleview's decoder), every malformed case with its
error, and scans / frame metadata / the rig across a real Zenoh session on loopback, read by teleview and by a
plain Zenoh subscriber, also joined with the video stream at a display node."""

from __future__ import annotations

import json
import socket
import struct
import time

import numpy as np
import pytest

from teleview.sensors import Frame, Scan
from teleview.transport.metadata import (
    SCAN_ENCODING,
    FrameMeta,
    MetadataError,
    decode,
    encode_frame_meta,
    encode_scan,
)

KEY = "teleview/x/scan/l"


def tiny_scan() -> Scan:
    return Scan(
        np.array([[1, 2, 3]], np.float32),
        "l",
        10,
        3,
        intensity=np.array([0.5], np.float32),
        time_ns=np.array([12]),
    )


def test_a_scan_is_a_foxglove_point_cloud_and_its_seq_the_attachment():
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    payload, attachment = encode_scan(tiny_scan(), capture_shift_ns=5)
    msg = PointCloud.FromString(payload)  # the oracle: Foxglove's own schema classes
    assert msg.frame_id == "l" and (msg.timestamp.seconds, msg.timestamp.nanos) == (0, 15)
    # PackedElementField numeric types: FLOAT32 = 7, FLOAT64 = 8
    assert [(f.name, f.offset, f.type) for f in msg.fields] == [
        ("x", 0, 7),
        ("y", 4, 7),
        ("z", 8, 7),
        ("intensity", 12, 7),
        ("time_offset_ns", 16, 8),
    ]
    assert msg.point_stride == 24 and msg.data == struct.pack("<4fd", 1, 2, 3, 0.5, 2.0)
    assert json.loads(attachment) == {"seq": 3}
    s = decode(KEY, payload, attachment)
    assert (s.lidar, s.seq, s.capture_ns) == ("l", 3, 15)
    assert s.points.tolist() == [[1, 2, 3]] and s.intensity.tolist() == [0.5] and s.time_ns.tolist() == [17]
    assert decode(KEY, payload).seq == 0  # a publisher that sends no attachment


def test_transport_metadata_scan_round_trip_exact_and_shifted(rng):
    n = 64 * 1024
    scan = Scan(
        rng.normal(size=(n, 3)).astype(np.float32),
        "lidar",
        123_456_789,
        7,
        intensity=rng.random(n).astype(np.float32),
        time_ns=123_456_789 + np.arange(n) * 97,
        beam=(np.arange(n) % 64).astype(np.int16),
        column=(np.arange(n) // 64).astype(np.int16),
    )
    back = decode("teleview/p/scan/lidar", *encode_scan(scan, capture_shift_ns=1_000))
    assert back.capture_ns == scan.capture_ns + 1_000 and back.seq == 7
    np.testing.assert_array_equal(back.points, scan.points)
    np.testing.assert_array_equal(back.time_ns, scan.time_ns + 1_000)
    np.testing.assert_array_equal(back.beam, scan.beam)
    np.testing.assert_array_equal(back.column, scan.column)
    text = encode_frame_meta(FrameMeta("cam_a", 41, 5_000, 40, {"exposure_us": 800}))
    assert json.loads(text) == {
        "camera": "cam_a",
        "seq": 41,
        "capture_ns": 5_000,
        "source_capture_ns": 40,
        "exposure_us": 800,
    }
    meta = decode("teleview/p/frame/cam_a", text)
    assert meta == FrameMeta("cam_a", 41, 5_000, 40, {"exposure_us": 800})


def _cloud(**changes) -> bytes:
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    msg = PointCloud.FromString(encode_scan(tiny_scan())[0])
    if "drop" in changes:
        del msg.fields[changes["drop"]]
    if "stride" in changes:
        msg.point_stride = changes["stride"]
    if "offset" in changes:
        msg.fields[0].offset = changes["offset"]
    return msg.SerializeToString()


@pytest.mark.parametrize(
    "key,payload,attachment,words",
    [
        ("teleview/x/blob/l", b"", None, ["not a teleview metadata key"]),
        ("other/x/scan/l", b"", None, ["not a teleview metadata key"]),
        (KEY, b"\xff\xff\xff", None, ["scan message", "not a foxglove.PointCloud"]),
        (KEY, _cloud(drop=2), None, ["lacks x, y, z"]),
        (KEY, _cloud(stride=7), None, ["not a whole number of 7-byte points"]),
        (KEY, _cloud(offset=22), None, ["field 'x' at offset 22 does not fit"]),
        (KEY, _cloud(), b"\xffseq", ["attachment is not JSON"]),
        (KEY, _cloud(), b'{"seq": "3"}', ["'seq' must be int"]),
        ("teleview/x/frame/cam", b"{not json", None, ["frame message is not JSON"]),
        ("teleview/x/frame/cam", b"[1, 2]", None, ["must be a JSON object"]),
        ("teleview/x/frame/cam", b'{"seq": "1", "capture_ns": 2}', None, ["'seq' must be int"]),
        (
            "teleview/x/frame/cam",
            b'{"seq": 1, "capture_ns": 2, "source_capture_ns": 1.5}',
            None,
            ["'source_capture_ns'"],
        ),
        ("teleview/x/rig", b"\xff\xfe", None, ["rig message does not hold a valid rig"]),
        ("teleview/x/rig", b"[rig]\nname = 3\n", None, ["rig message does not hold a valid rig"]),
    ],
)
def test_transport_metadata_malformed_messages_name_the_fault(key, payload, attachment, words):
    with pytest.raises(MetadataError) as exc:
        decode(key, payload, attachment)
    assert str(exc.value).startswith(f"{key}:")
    for w in words:
        assert w in str(exc.value)


def free_tcp_port() -> int:
    s = socket.socket()
    s.bind(("127.0.0.1", 0))
    p = s.getsockname()[1]
    s.close()
    return p


def wait(pred, timeout_s=10.0):
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end and not pred():
        time.sleep(0.05)
    return pred()


def test_transport_metadata_over_zenoh_loopback(rng):
    pytest.importorskip("zenoh")
    from teleview.transport.metadata import MetadataPublisher, MetadataSubscriber
    from teleview.transport.pattern import PatternSource

    rig = PatternSource(["cam_a", "cam_b"], 640, 480, 25).rig
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = MetadataPublisher("t1", listen=[ep], rig=rig)
    sub = MetadataSubscriber("t1", connect=[ep])
    try:
        assert wait(lambda: (pub.publish_frame(FrameMeta("cam_a", 0, 1, 1)), sub.received > 0)[1])
        scans = [
            Scan(rng.normal(size=(1000, 3)).astype(np.float32), "lidar", 10_000 + i, i) for i in range(5)
        ]
        for s in scans:
            pub.publish_scan(s)
        pub.publish_frame(FrameMeta("cam_b", 12, 2_000, 1_900))
        got = [sub.scans.get(timeout=5) for _ in scans]
        assert [g.seq for g in got] == [0, 1, 2, 3, 4]
        for g, s in zip(got, scans, strict=True):
            np.testing.assert_array_equal(g.points, s.points)
        assert wait(lambda: sub.frame_meta("cam_b", 2_000) is not None)
        assert sub.frame_meta("cam_b", 2_000).source_capture_ns == 1_900
        back = sub.rig(timeout_s=5)
        assert back is not None and sorted(back.cameras) == ["cam_a", "cam_b"]
        np.testing.assert_array_equal(back.camera("cam_a").K, rig.camera("cam_a").K)
        # a corrupt message on the same key space is counted, not raised
        pub._put("teleview/t1/scan/lidar", b"garbage", SCAN_ENCODING)
        assert wait(lambda: sub.bad == 1)
    finally:
        pub.close()
        sub.close()


def test_a_plain_zenoh_subscriber_reads_the_scans_with_foxglove_s_schema(rng):
    """Another tool on the same Zenoh network: it subscribes to the documented key, sees the documented encoding
    and decodes the payload with Foxglove's protobuf classes alone."""
    import zenoh
    from foxglove_schemas_protobuf.PointCloud_pb2 import PointCloud

    from teleview.transport.metadata import MetadataPublisher, zenoh_config

    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    pub = MetadataPublisher("t2", listen=[ep])
    other = zenoh.open(zenoh_config(connect=[ep]))
    got = []
    sub = other.declare_subscriber(
        "teleview/t2/scan/*", lambda s: got.append((str(s.encoding), s.payload.to_bytes()))
    )
    try:
        scan = Scan(rng.normal(size=(500, 3)).astype(np.float32), "lidar", 2_000_000_000, 4)
        assert wait(lambda: (pub.publish_scan(scan), bool(got))[1])
        encoding, payload = got[-1]
        assert encoding == "application/protobuf;foxglove.PointCloud"
        msg = PointCloud.FromString(payload)
        assert msg.frame_id == "lidar" and msg.timestamp.seconds == 2 and msg.point_stride == 24
        xyz = np.frombuffer(
            msg.data,
            np.dtype(
                {"names": ["x", "y", "z"], "formats": ["<f4"] * 3, "offsets": [0, 4, 8], "itemsize": 24}
            ),
        )
        np.testing.assert_array_equal(np.stack([xyz["x"], xyz["y"], xyz["z"]], 1), scan.points)
    finally:
        sub.undeclare()
        other.close()
        pub.close()


def test_transport_display_joins_video_with_metadata_late_start():
    """A display that starts after the camera still numbers frames as the sender did (from the metadata), and
    delivers the lidar scans the camera node's source produced, between the frames."""
    pytest.importorskip("zenoh")
    pytest.importorskip("gi")
    from test_transport_loopback import Recording, free_ports

    from teleview.transport.camera_node import CameraNode
    from teleview.transport.display_node import DisplaySource
    from teleview.transport.metadata import MetadataPublisher, MetadataSubscriber
    from teleview.transport.pattern import read_barcode
    from teleview.transport.pipelines import Link

    class WithScans(Recording):
        def read(self, timeout_s=None):
            f = super().read(timeout_s)
            if isinstance(f, Frame) and f.seq % 5 == 0:
                self._pending.append(
                    Scan(np.full((100, 3), f.seq, np.float32), "lidar", f.capture_ns, f.seq // 5)
                )
            return f

    (port,) = free_ports(1)
    ep = f"tcp/127.0.0.1:{free_tcp_port()}"
    src = WithScans(["cam0"], 320, 240, 25, duration_s=4.0)
    node = CameraNode(
        src, {"cam0": [Link("127.0.0.1", port)]}, metadata=MetadataPublisher("t2", listen=[ep], rig=src.rig)
    )
    node.start()
    time.sleep(1.0)  # the display comes up a second late
    disp = DisplaySource({"cam0": Link("127.0.0.1", port)}, metadata=MetadataSubscriber("t2", connect=[ep]))
    frames, scans = [], []
    t_end = time.monotonic() + 6
    assert disp.fetch_rig(5) is not None and "cam0" in disp.rig.cameras  # the sender's rig, over Zenoh
    while time.monotonic() < t_end:
        x = disp.read(0.2)
        if isinstance(x, Frame):
            frames.append(x)
        elif isinstance(x, Scan):
            scans.append(x)
    node.stop()
    disp.close()
    assert len(frames) >= 30 and len(scans) >= 5, (len(frames), len(scans))
    sent = {cap: seq for _, seq, cap in src.sent}
    late = frames[5:]  # the metadata session needs a moment to connect
    assert all(f.seq == sent[f.capture_ns] == read_barcode(f.image) for f in late)
    assert min(f.seq for f in late) >= 25, "numbered by the sender, not from 0 at the display"
    for s in scans:
        assert np.all(s.points == s.seq * 5)  # the scan's content survived, with its sender-side seq
