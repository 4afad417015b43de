"""H.264 recordings (``foxglove.CompressedVideo`` in MCAP): written by teleview, checked with the ``mcap`` library's
own reader against Foxglove's schema rules, replayed by teleview with PSNR (OpenCV's) against the source frames."""

from __future__ import annotations

import subprocess
import sys

import cv2
import numpy as np
import pytest

from teleview.geometry import CameraModel
from teleview.rig import CameraSpec, Rig
from teleview.sensors import Frame
from teleview.sensors.mcap_io import McapError, McapSource, McapWriter, record
from teleview.sources import open_source
from teleview.sources.video import h264_decoder, h264_encoder

gst = pytest.importorskip("teleview.transport.gst")
if gst.missing_elements(["x264enc", "avdec_h264", "h264parse"]):
    pytest.skip("GStreamer's x264enc, h264parse and avdec_h264 are needed", allow_module_level=True)

SIM = "sim:duration=1.2,width=320,height=180,lidar=off"


def _nals(data: bytes) -> list[int]:
    """NAL unit types of an Annex-B access unit."""
    out, pos = [], data.find(b"\x00\x00\x01")
    while pos >= 0:
        out.append(data[pos + 3] & 0x1F)
        pos = data.find(b"\x00\x00\x01", pos + 3)
    return out


@pytest.fixture(scope="module")
def recorded(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("video")
    frames = [s for s in open_source(SIM) if isinstance(s, Frame)]
    path = tmp / "sim_h264.mcap"
    record(open_source(SIM), path, image_format="h264", video_encoder=h264_encoder())
    jpeg = tmp / "sim_jpeg.mcap"
    record(open_source(SIM), jpeg, image_format="jpeg")
    return frames, path, jpeg


def test_the_file_follows_foxglove_compressed_video(recorded):
    """Read with the mcap library (not teleview's reader): schema, encoding and per-message H.264 rules."""
    from mcap.reader import make_reader
    from mcap_protobuf.decoder import DecoderFactory

    frames, path, _ = recorded
    per_topic: dict[str, list] = {}
    with open(path, "rb") as f:
        reader = make_reader(f, decoder_factories=[DecoderFactory()])
        for schema, channel, message, decoded in reader.iter_decoded_messages(
            topics=["/cam_a/video", "/cam_b/video"]
        ):
            assert schema.name == "foxglove.CompressedVideo" and schema.encoding == "protobuf"
            assert channel.message_encoding == "protobuf"
            assert decoded.format == "h264" and decoded.frame_id == channel.topic.split("/")[1]
            stamp = decoded.timestamp.seconds * 10**9 + decoded.timestamp.nanos
            assert stamp == message.log_time
            per_topic.setdefault(channel.topic, []).append(_nals(decoded.data))
    n = {c: sum(f.camera == c for f in frames) for c in ("cam_a", "cam_b")}
    assert {t: len(v) for t, v in per_topic.items()} == {
        "/cam_a/video": n["cam_a"],
        "/cam_b/video": n["cam_b"],
    }
    for units in per_topic.values():
        assert (
            7 in units[0] and 8 in units[0] and 5 in units[0]
        )  # the first message: SPS, PPS and an IDR slice
        for nal in units:
            assert sum(t in (1, 5) for t in nal) >= 1  # one frame's slices in every message
            if 5 in nal:
                assert 7 in nal  # every key frame carries its SPS


def test_replay_matches_the_source_frames(recorded):
    frames, path, jpeg = recorded
    with open_source(str(path)) as replay:
        got = [s for s in replay if isinstance(s, Frame)]
        assert not replay.report.damaged
    assert [(f.camera, f.capture_ns, f.seq) for f in got] == [(f.camera, f.capture_ns, f.seq) for f in frames]
    psnr = [cv2.PSNR(a.image, b.image) for a, b in zip(frames, got, strict=True)]
    with open_source(str(jpeg)) as replay:
        psnr_jpeg = [cv2.PSNR(a.image, b.image) for a, b in zip(frames, replay, strict=True)]
    assert min(psnr) > 32.0
    assert abs(np.mean(psnr) - np.mean(psnr_jpeg)) < 2.0  # the default quality is JPEG 90's, within 2 dB here
    assert path.stat().st_size * 3 < jpeg.stat().st_size


def test_odd_sizes_and_a_size_change_are_replayed_at_their_own_size(tmp_path):
    K = np.array([[60.0, 0, 32.0], [0, 60.0, 23.0], [0, 0, 1]])
    rig = Rig("odd", cameras={"cam": CameraSpec(CameraModel("cam", 65, 47, K), rate_hz=10.0)})
    rng = np.random.default_rng(3)
    base = cv2.resize(rng.integers(0, 256, (5, 6, 3), dtype=np.uint8), (96, 72))
    frames = [
        Frame(np.ascontiguousarray(base[:47, i : i + 65]), "cam", 10**9 + i * 10**8, i) for i in range(6)
    ]
    frames += [
        Frame(np.ascontiguousarray(base[:60, :80]), "cam", 2 * 10**9 + i * 10**8, 6 + i) for i in range(3)
    ]
    path = tmp_path / "odd.mcap"
    with McapWriter(path, rig, image_format="h264", video_encoder=h264_encoder(quantizer=10)) as w:
        for f in frames:
            w.write(f)
    with McapSource(path, video_decoder=h264_decoder) as replay:
        got = list(replay)
    assert [g.image.shape for g in got] == [f.image.shape for f in frames]  # 65x47 cropped back from 72x48
    assert [g.capture_ns for g in got] == [f.capture_ns for f in frames]
    assert (
        min(cv2.PSNR(f.image, g.image) for f, g in zip(frames, got, strict=True)) > 30.0
    )  # 4:2:0 on sharp colour edges


def test_without_a_decoder_the_reader_says_how_to_open_it(recorded):
    _, path, _ = recorded
    with pytest.raises(McapError, match="H.264 video.*open_source"):
        McapSource(path)
    with pytest.raises(McapError, match="needs a video_encoder"):
        McapWriter(path.with_name("x.mcap"), open_source(SIM).rig, image_format="h264")


def test_cli_record_video_h264_then_info(tmp_path):
    out = tmp_path / "rec.mcap"
    run = [sys.executable, "-m", "teleview.cli.main"]
    proc = subprocess.run(
        [*run, "record", SIM, "--out", str(out), "--video", "h264", "--h264-quality", "30"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 0, proc.stderr
    proc = subprocess.run([*run, "info", str(out), "-n", "4"], capture_output=True, text=True, timeout=120)
    assert proc.returncode == 0, proc.stderr
    assert "cam_a" in proc.stdout and "0 damaged" not in proc.stdout
    proc = subprocess.run(
        [*run, "record", SIM, "--out", str(tmp_path / "b.mcap"), "--h264-quality", "30"],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2 and "--video h264 only" in proc.stderr


def test_recording_colour_conversion_is_bt601_limited_range_and_beats_picked_chroma():
    from teleview.transport.h264_decoder import i420_to_rgb_linear, rgb_to_i420

    # BT.601 limited range (ITU-R BT.601): white is Y 235, black Y 16, grey chroma 128
    flat = rgb_to_i420(np.full((4, 8, 3), 255, np.uint8))
    assert (flat[:4] == 235).all() and (flat[4:] == 128).all()
    assert (rgb_to_i420(np.zeros((4, 8, 3), np.uint8))[:4] == 16).all()
    # OpenCV's own I420 conversion of the same image agrees on flat colours (the same matrix)
    colour = np.full((4, 8, 3), (200, 100, 50), np.uint8)
    assert np.abs(rgb_to_i420(colour).astype(int) - cv2.cvtColor(colour, cv2.COLOR_RGB2YUV_I420)).max() <= 1
    assert np.abs(i420_to_rgb_linear(rgb_to_i420(colour), 8, 4).astype(int) - colour).max() <= 1
    frame = next(s for s in open_source(SIM) if isinstance(s, Frame)).image
    h, w = frame.shape[:2]
    ours = cv2.PSNR(frame, i420_to_rgb_linear(rgb_to_i420(frame), w, h))
    opencv = cv2.PSNR(
        frame, cv2.cvtColor(cv2.cvtColor(frame, cv2.COLOR_RGB2YUV_I420), cv2.COLOR_YUV2RGB_I420)
    )
    assert ours > opencv + 0.5
