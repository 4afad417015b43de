"""MCAP recording and replay: round trip, other MCAP readers, crashes (truncation, SIGKILL) and damaged files."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
import zlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from teleview.geometry import CameraModel, as_transform, rotation_z
from teleview.rig import CameraSpec, LidarSpec, Rig
from teleview.sensors import Frame, Scan, Source
from teleview.sensors.mcap_io import McapError, McapSource, McapWriter, record

T0_NS = 1_700_000_000_000_000_000  # a Unix-epoch capture time, beyond float64's exact integers


def tiny_rig() -> Rig:
    k = np.array([[52.0, 0, 31.5], [0, 51.0, 23.5], [0, 0, 1]])
    rig_from_cam = as_transform(rotation_z(0.3), [0.1, -0.2, 1.5])
    cam = CameraModel(
        "cam", 64, 48, k, dist=[0.01, -0.002, 0.0005, 0.0001, 0.0], world_from_camera=rig_from_cam
    )
    lidar = LidarSpec(
        "lidar", as_transform(rotation_z(-0.1), [0.0, 0.0, 2.0]), rate_hz=10.0, beams=8, columns=64
    )
    return Rig("tiny", cameras={"cam": CameraSpec(cam, rate_hz=20.0)}, lidars={"lidar": lidar})


def smooth_image(i: int, h: int = 48, w: int = 64) -> np.ndarray:
    yy, xx = np.mgrid[0:h, 0:w]
    r = (xx * 4 + i * 9) % 256
    g = (yy * 5 + i * 3) % 256
    b = ((xx + yy) * 2) % 256
    return np.stack([r, g, b], axis=2).astype(np.uint8)


class TinySource(Source):
    """A real Source: frames of a 64x48 camera at 20 Hz and 8x64-point scans at 10 Hz, in capture order."""

    def __init__(
        self, n_frames: int = 10, n_points: int = 512, noise_images: bool = False, endless: bool = False
    ):
        self.rig = tiny_rig()
        self.n_points, self.noise, self.endless = n_points, noise_images, endless
        self._rng = np.random.default_rng(7)
        self.listed = [] if endless else [self._make(i) for i in range(2 * n_frames)]
        self.listed = [s for s in self.listed if s is not None]
        self._i = 0

    def _make(self, k: int) -> Frame | Scan | None:
        i, is_scan = divmod(k, 2)
        t = T0_NS + i * 50_000_000
        if not is_scan:
            img = self._rng.integers(0, 256, (48, 64, 3), dtype=np.uint8) if self.noise else smooth_image(i)
            return Frame(img, "cam", t, i)
        if i % 2:
            return None
        n = self.n_points
        pts = self._rng.normal(0, 5, (n, 3)).astype(np.float32)
        return Scan(
            pts,
            "lidar",
            t + 7,
            i // 2,
            intensity=self._rng.random(n).astype(np.float32),
            time_ns=t + 7 + np.arange(n, dtype=np.int64) * 195_313,
            beam=np.arange(n) % 8,
            column=np.arange(n) // 8,
        )

    def read(self, timeout_s=None):
        if self.endless:
            s = None
            while s is None:
                s = self._make(self._i)
                self._i += 1
            return s
        if self._i >= len(self.listed):
            self.finished = True
            return None
        self._i += 1
        return self.listed[self._i - 1]


def assert_same(a, b) -> None:
    assert type(a) is type(b) and a.sensor == b.sensor and a.capture_ns == b.capture_ns and a.seq == b.seq
    if isinstance(a, Frame):
        np.testing.assert_array_equal(a.image, b.image)
    else:
        for name in ("points", "intensity", "time_ns", "beam", "column"):
            np.testing.assert_array_equal(getattr(a, name), getattr(b, name), err_msg=name)


@pytest.fixture(scope="module")
def recording(tmp_path_factory) -> tuple[Path, list]:
    path = tmp_path_factory.mktemp("mcap") / "tiny.mcap"
    src = TinySource()
    stats = record(src, path, image_format="png")
    assert stats.total == len(src.listed) == 15
    return path, src.listed


def test_round_trip_png_is_exact_and_restores_rig(recording):
    from teleview.rig.toml_io import rig_to_toml

    path, samples = recording
    with McapSource(path) as src:
        out = list(src)
        report = src.report
        rig = src.rig
    assert len(out) == len(samples)
    for a, b in zip(samples, out, strict=True):
        assert_same(a, b)
    assert report.complete and report.truncated_at is None and not report.damaged
    assert report.delivered == {"/cam/image": 10, "/lidar/points": 5}
    assert rig_to_toml(rig) == rig_to_toml(tiny_rig())  # float64 values bit for bit (rig.toml uses repr)
    np.testing.assert_array_equal(rig.camera("cam").K, tiny_rig().camera("cam").K)


def test_jpeg_images_equal_opencv_decode_of_opencv_encode(tmp_path):
    # oracle: what OpenCV itself gives for encode(quality 85) then decode of the same image
    src = TinySource(n_frames=3, noise_images=True)
    record(src, tmp_path / "j.mcap", image_format="jpeg", jpeg_quality=85)
    frames = [s for s in McapSource(tmp_path / "j.mcap") if isinstance(s, Frame)]
    originals = [s for s in src.listed if isinstance(s, Frame)]
    for a, b in zip(originals, frames, strict=True):
        ok, buf = cv2.imencode(
            ".jpg", cv2.cvtColor(a.image, cv2.COLOR_RGB2BGR), [cv2.IMWRITE_JPEG_QUALITY, 85]
        )
        expect = cv2.cvtColor(cv2.imdecode(buf, cv2.IMREAD_COLOR), cv2.COLOR_BGR2RGB)
        np.testing.assert_array_equal(b.image, expect)


def test_official_mcap_reader_validates_and_decodes_foxglove_schemas(recording):
    from mcap.reader import make_reader
    from mcap.stream_reader import StreamReader
    from mcap_protobuf.decoder import DecoderFactory

    path, samples = recording
    # the official streaming reader with every CRC checked (chunks, attachment, summary via footer)
    records = list(StreamReader(str(path), validate_crcs=True).records)
    footer = records[-1]
    assert type(footer).__name__ == "Footer"
    # the footer's summary CRC as the MCAP spec defines it: CRC-32 of every byte from the summary start through
    # the footer's summary_offset_start field
    raw = path.read_bytes()
    assert footer.summary_crc == zlib.crc32(raw[footer.summary_start : len(raw) - 8 - 4])
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        summary = reader.get_summary()
        topics = {c.topic: summary.schemas[c.schema_id] for c in summary.channels.values()}
        assert {t: (s.name, s.encoding) for t, s in topics.items()} == {
            "/cam/image": ("foxglove.CompressedImage", "protobuf"),
            "/cam/calibration": ("foxglove.CameraCalibration", "protobuf"),
            "/lidar/points": ("foxglove.PointCloud", "protobuf"),
            "/tf": ("foxglove.FrameTransforms", "protobuf"),
        }
        assert summary.statistics.message_count == 15 + 2
        assert [a.name for a in reader.iter_attachments()] == ["rig.toml"]
        assert "rig_toml" in next(iter(reader.iter_metadata())).metadata
        decoded = list(reader.iter_decoded_messages(log_time_order=True))
    scans = [s for s in samples if isinstance(s, Scan)]
    images = [(m, d) for _, c, m, d in decoded if c.topic == "/cam/image"]
    clouds = [(m, d) for _, c, m, d in decoded if c.topic == "/lidar/points"]
    assert len(images) == 10 and len(clouds) == 5
    for msg, img in images:
        # schema field checks: Foxglove reads timestamp, frame_id, format and data
        assert img.format == "png" and img.frame_id == "cam"
        assert img.timestamp.seconds * 10**9 + img.timestamp.nanos == msg.log_time
        assert cv2.imdecode(np.frombuffer(img.data, np.uint8), cv2.IMREAD_COLOR).shape == (48, 64, 3)
    for (msg, cloud), scan in zip(clouds, scans, strict=True):
        assert cloud.frame_id == "lidar" and msg.log_time == scan.capture_ns
        fields = {f.name: (f.offset, f.type) for f in cloud.fields}
        # PackedElementField.NumericType: FLOAT32 = 7, FLOAT64 = 8, INT16 = 4
        assert fields == {
            "x": (0, 7),
            "y": (4, 7),
            "z": (8, 7),
            "intensity": (12, 7),
            "time_offset_ns": (16, 8),
            "beam": (24, 4),
            "column": (26, 4),
        }
        assert cloud.point_stride == 28 and len(cloud.data) == 28 * len(scan)
        xyz = np.frombuffer(cloud.data, np.float32).reshape(-1, 7)[:, :3]
        np.testing.assert_array_equal(xyz, scan.points)
    tf = next(d for _, c, _, d in decoded if c.topic == "/tf")
    cam_tf = next(t for t in tf.transforms if t.child_frame_id == "cam")
    assert cam_tf.parent_frame_id == "rig"
    np.testing.assert_allclose(
        [cam_tf.translation.x, cam_tf.translation.y, cam_tf.translation.z], [0.1, -0.2, 1.5]
    )
    # rotation_z(0.3) as a quaternion (x, y, z, w) = (0, 0, sin 0.15, cos 0.15)
    np.testing.assert_allclose(
        [cam_tf.rotation.x, cam_tf.rotation.y, cam_tf.rotation.z, cam_tf.rotation.w],
        [0, 0, np.sin(0.15), np.cos(0.15)],
        atol=1e-12,
    )


def test_rerun_mcap_loader_reads_images_and_points(recording):
    # Rerun's own (Rust) MCAP loader with its Foxglove decoders: an independent MCAP tool
    from rerun.chunk import McapReader

    path, samples = recording
    images = points = 0
    for chunk in McapReader(path).stream():
        batch = chunk.to_record_batch()
        if chunk.entity_path == "/cam/image" and "EncodedImage:blob" in batch.schema.names:
            images += sum(1 for v in batch.column("EncodedImage:blob").to_pylist() if v)
        if chunk.entity_path == "/lidar/points" and "Points3D:positions" in batch.schema.names:
            points += sum(len(v) for v in batch.column("Points3D:positions").to_pylist() if v)
    assert images == 10
    assert points == sum(len(s) for s in samples if isinstance(s, Scan))


def _chunk_ends(path: Path) -> list[int]:
    """End offsets of the sample chunks, from the official reader's view of the summary (independent of ours)."""
    from mcap.reader import make_reader

    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    data_topics = {cid for cid, c in summary.channels.items() if c.topic in ("/cam/image", "/lidar/points")}
    ends = []
    for ci in summary.chunk_indexes:
        if set(ci.message_index_offsets) & data_topics:
            ends.append(ci.chunk_start_offset + ci.chunk_length)
    return sorted(ends)


def test_truncated_file_reads_up_to_last_complete_sample(recording, tmp_path):
    path, samples = recording
    data = path.read_bytes()
    ends = _chunk_ends(path)
    assert len(ends) == len(samples)
    first_chunk = min(ends) - 1
    rng = np.random.default_rng(3)
    cuts = sorted(
        {*rng.integers(first_chunk, len(data), 40).tolist(), *ends, *(e - 1 for e in ends), len(data) - 1}
    )
    for cut in cuts:
        p = tmp_path / "cut.mcap"
        p.write_bytes(data[:cut])
        expected = sum(e <= cut for e in ends)
        with McapSource(p) as src:
            out = list(src)
            rep = src.report
        assert len(out) == expected, f"cut at {cut}"
        assert rep.recovered == expected and not rep.damaged, (cut, rep.summary())
        for a, b in zip(samples, out, strict=False):
            assert_same(a, b)


def test_truncated_before_the_rig_is_a_clear_error(recording, tmp_path):
    data = recording[0].read_bytes()
    p = tmp_path / "head.mcap"
    p.write_bytes(data[:5])
    with pytest.raises(McapError, match=r"head.mcap: not an MCAP file \(5 bytes"):
        McapSource(p)
    p.write_bytes(data[:60])  # header record, then the attachment is cut
    with pytest.raises(McapError, match=r"head.mcap: no 'rig.toml' attachment.*--rig"):
        McapSource(p)
    with McapSource(p, rig=tiny_rig()) as src:
        assert list(src) == [] and src.report.truncated_at is not None


_CHILD = """
import sys, time
sys.path.insert(0, {tests!r})
from test_mcap import TinySource
from teleview.sensors.mcap_io import McapWriter
src = TinySource(endless=True, n_points=2000)
with McapWriter({out!r}, src.rig, image_format="png") as w:
    n = 0
    while True:
        w.write(src.read())
        n += 1
        print(n, flush=True)
        time.sleep(0.002)
"""


def test_writer_killed_with_sigkill_leaves_a_readable_file(tmp_path):
    out = tmp_path / "killed.mcap"
    code = _CHILD.format(tests=str(Path(__file__).parent), out=str(out))
    proc = subprocess.Popen([sys.executable, "-c", code], stdout=subprocess.PIPE, text=True)
    written = 0
    deadline = time.monotonic() + 60
    while written < 40 and time.monotonic() < deadline:
        line = proc.stdout.readline()
        if not line:
            break
        written = int(line)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait(timeout=10)
    assert written >= 40, "the child wrote too little before the deadline"
    with McapSource(out) as src:
        got = list(src)
        rep = src.report
    assert not rep.complete and not rep.damaged
    # every sample acknowledged before the kill is there; at most a few more written after the last print
    assert written <= len(got) <= written + 20
    assert [s.capture_ns for s in got] == sorted(s.capture_ns for s in got)
    ref = TinySource(endless=True, n_points=2000)
    for s in got[:written]:
        assert_same(ref.read(), s)


def _flip(data: bytes, at: int) -> bytes:
    b = bytearray(data)
    b[at] ^= 0xFF
    return bytes(b)


def test_damaged_chunk_is_reported_with_offset_and_topic_and_skipped(recording, tmp_path):
    from mcap.reader import make_reader

    path, samples = recording
    data = path.read_bytes()
    with open(path, "rb") as f:
        summary = make_reader(f).get_summary()
    image_cid = next(cid for cid, c in summary.channels.items() if c.topic == "/cam/image")
    victim = [ci for ci in summary.chunk_indexes if image_cid in ci.message_index_offsets][4]
    p = tmp_path / "bad.mcap"
    p.write_bytes(_flip(data, victim.chunk_start_offset + victim.chunk_length - 100))  # inside the PNG
    with McapSource(p) as src:
        out = list(src)
        rep = src.report
    assert len(out) == len(samples) - 1
    assert [(d.offset, d.topic) for d in rep.damaged] == [(victim.chunk_start_offset, "/cam/image")]
    assert "CRC mismatch" in rep.damaged[0].reason
    lost = next(s for s in samples if isinstance(s, Frame) and s.seq == 4)
    assert lost.capture_ns not in {s.capture_ns for s in out if isinstance(s, Frame)}


def test_damaged_record_length_resyncs_at_next_chunk(recording, tmp_path):
    from mcap.reader import make_reader

    path, samples = recording
    data = bytearray(path.read_bytes())
    with open(path, "rb") as f:
        chunks = sorted(make_reader(f).get_summary().chunk_indexes, key=lambda c: c.chunk_start_offset)
    victim = chunks[6]
    data[victim.chunk_start_offset + 1 : victim.chunk_start_offset + 9] = (2**62).to_bytes(8, "little")
    p = tmp_path / "len.mcap"
    p.write_bytes(bytes(data))
    with McapSource(p) as src:
        out = list(src)
        rep = src.report
    assert len(rep.damaged) == 1 and rep.damaged[0].offset == victim.chunk_start_offset
    assert "resumed at the next intact chunk" in rep.damaged[0].reason
    assert len(out) == len(samples) - 1


def _foreign_file(
    path: Path, rig: Rig | None, images: list[tuple[int, bytes]], rig_last: bool = False
) -> None:
    """A file written by the official mcap Writer (schemas inside chunks, its own layout), maybe out of order."""
    from foxglove_schemas_protobuf.CompressedImage_pb2 import CompressedImage
    from mcap.writer import Writer

    from teleview.sensors.mcap_io import _descriptor_set

    with open(path, "wb") as f:
        w = Writer(f, chunk_size=200)
        w.start()
        from teleview.rig.toml_io import rig_to_toml

        if rig is not None and not rig_last:
            w.add_attachment(0, 0, "rig.toml", "application/toml", rig_to_toml(rig).encode())
        sid = w.register_schema("foxglove.CompressedImage", "protobuf", _descriptor_set(CompressedImage))
        cid = w.register_channel("/cam/image", "protobuf", sid)
        for seq, (t, payload) in enumerate(images):
            msg = CompressedImage(format="png", frame_id="cam", data=payload)
            w.add_message(cid, log_time=t, publish_time=t, data=msg.SerializeToString(), sequence=seq)
        if rig is not None and rig_last:
            w.add_attachment(0, 0, "rig.toml", "application/toml", rig_to_toml(rig).encode())
        w.finish()


def _png(i: int) -> bytes:
    return cv2.imencode(".png", cv2.cvtColor(smooth_image(i), cv2.COLOR_RGB2BGR))[1].tobytes()


def test_bad_message_in_foreign_file_is_reported_and_skipped(tmp_path):
    p = tmp_path / "foreign.mcap"
    images = [(1000 + i, _png(i)) for i in range(6)]
    images[2] = (1002, b"not an image at all")
    _foreign_file(p, tiny_rig(), images)
    with McapSource(p) as src:
        out = list(src)
        rep = src.report
    assert [f.capture_ns for f in out] == [1000, 1001, 1003, 1004, 1005]
    np.testing.assert_array_equal(out[2].image, smooth_image(3))
    assert len(rep.damaged) == 1 and rep.damaged[0].topic == "/cam/image"
    assert "message 2 does not decode as foxglove.CompressedImage" in rep.damaged[0].reason


def test_out_of_order_file_is_replayed_in_capture_order(tmp_path):
    p = tmp_path / "shuffled.mcap"
    times = [5000, 1000, 3000, 2000, 4000, 9000, 6000]
    _foreign_file(p, tiny_rig(), [(t, _png(i)) for i, t in enumerate(times)])
    with McapSource(p) as src:
        got = [f.capture_ns for f in src]
    assert got == sorted(times)


def test_missing_rig_and_not_mcap_are_clear_errors(tmp_path):
    p = tmp_path / "norig.mcap"
    _foreign_file(p, None, [(1, _png(0))])
    with pytest.raises(McapError, match=r"norig.mcap: no 'rig.toml' attachment"):
        McapSource(p)
    with McapSource(p, rig=tiny_rig()) as src:
        assert len(list(src)) == 1
    txt = tmp_path / "notes.mcap"
    txt.write_text("hello, this is not a recording")
    with pytest.raises(McapError, match=r"notes.mcap: not an MCAP file \(starts with b'hello, t'"):
        McapSource(txt)
    with pytest.raises(McapError, match=r"nothere.mcap: no such MCAP file"):
        McapSource(tmp_path / "nothere.mcap")


def test_realtime_replay_is_paced_by_capture_time(recording):
    path, samples = recording
    span_s = (samples[-1].capture_ns - samples[0].capture_ns) / 1e9  # 0.45 s of capture time
    t = time.perf_counter()
    with McapSource(path, realtime=True, speed=2.0) as src:
        n = len(list(src))
    elapsed = time.perf_counter() - t
    assert n == len(samples)
    assert span_s / 2 - 0.01 <= elapsed < span_s / 2 + 1.0


def test_writer_rejects_bad_options_and_negative_times(tmp_path):
    with pytest.raises(McapError, match="image_format must be 'jpeg', 'png' or 'h264'"):
        McapWriter(tmp_path / "x.mcap", tiny_rig(), image_format="bmp")
    with McapWriter(tmp_path / "y.mcap", tiny_rig()) as w:
        with pytest.raises(McapError, match=r"Frame 0 of 'cam' has capture time -5 ns"):
            w.write(Frame(smooth_image(0), "cam", -5, 0))


def test_rig_attachment_after_the_messages_is_found_through_the_summary(tmp_path):
    from teleview.rig.toml_io import rig_to_toml

    p = tmp_path / "late_rig.mcap"
    _foreign_file(p, tiny_rig(), [(10 + i, _png(i)) for i in range(3)], rig_last=True)
    with McapSource(p) as src:
        assert rig_to_toml(src.rig) == rig_to_toml(tiny_rig())
        assert len(list(src)) == 3 and not src.report.damaged
