"""`teleview demo` and `teleview console --headless` run end to end as a user runs them (real CLI, real sim)."""

from __future__ import annotations

import json
import subprocess
import sys

import cv2
import numpy as np
import pytest

pytestmark = pytest.mark.slow


def _teleview(*args, timeout=300):
    return subprocess.run([sys.executable, "-m", "teleview.cli.main", *args], capture_output=True, text=True, timeout=timeout)


def test_demo_headless_writes_frames_with_lidar_points_and_a_summary(tmp_path):
    out = tmp_path / "demo"
    proc = _teleview("demo", "--headless", "--frames", "3", "--out", str(out), "--width", "320", "--height", "180")
    assert proc.returncode == 0, proc.stderr
    summary = json.loads((out / "summary.json").read_text())
    assert set(summary["cameras"]) == {"cam_a", "cam_b"}
    assert summary["frames_written"] == 6 and summary["scans"] >= 1
    pngs = sorted(out.glob("cam_a_*.png"))
    assert len(pngs) == 3
    # the lidar points are drawn in: the last frame differs from the plain sim frame where points landed
    from teleview.sim import MineDrift, SimConfig

    drift = MineDrift(SimConfig(seed=0).with_camera_size(320, 180))
    plain = drift.camera_frame("cam_a", 2).image
    drawn = cv2.cvtColor(cv2.imread(str(pngs[-1])), cv2.COLOR_BGR2RGB)
    changed = np.any(plain != drawn, axis=2).mean()
    assert 0.01 < changed < 0.9, changed
    assert summary["cameras"]["cam_a"]["mean_lidar_points_drawn"] > 100
    # run again into the same folder: refused before any work, nothing of the first run touched; --force writes
    before = {p.name: p.read_bytes() for p in out.iterdir()}
    again = _teleview("demo", "--headless", "--frames", "2", "--out", str(out), "--width", "320", "--height", "180")
    assert again.returncode == 2 and "--force" in again.stderr and "Traceback" not in again.stderr
    assert len(again.stderr.strip().splitlines()) == 1
    assert {p.name: p.read_bytes() for p in out.iterdir()} == before
    forced = _teleview(
        "demo", "--headless", "--frames", "2", "--out", str(out), "--width", "320", "--height", "180", "--force"
    )
    assert forced.returncode == 0, forced.stderr
    assert json.loads((out / "summary.json").read_text())["frames_written"] == 4


def test_console_headless_writes_every_view_and_timing(tmp_path):
    out = tmp_path / "console"
    proc = _teleview("console", "--headless", "--source", "sim:width=320,height=180,columns=256", "--frames", "4",
                     "--out", str(out))
    assert proc.returncode == 0, proc.stderr
    timing = json.loads((out / "timing.json").read_text())
    written = timing["images_written"]
    assert written["cam_a"] >= 4
    for view in ("augmented", "novel_behind", "novel_between", "depth"):
        assert written.get(view, 0) >= 3, (view, written)
        assert len(list((out / view).glob("*.png"))) == written[view]
    assert timing["stages_ms"]["total_ms"] > 0
    assert all(timing["encoded_bytes"][s] > 0 for s in written)


def test_help_is_there_for_every_command():
    for cmd in (["--help"], ["demo", "--help"], ["console", "--help"]):
        proc = _teleview(*cmd, timeout=120)
        assert proc.returncode == 0 and "Usage" in proc.stdout, (cmd, proc.stderr)


def test_render_writes_views_depth_and_timing(tmp_path):
    out = tmp_path / "render"
    proc = _teleview("render", "sim:width=320,height=180,columns=256,duration=1", "--out", str(out), "-n", "3")
    assert proc.returncode == 0, proc.stderr
    timing = json.loads((out / "timing.json").read_text())
    assert timing["frames"] == 3 and timing["stage_ms_median"]["total"] > 0
    for stem in ("augmented", "novel_behind", "novel_between", "depth", "depth_mm"):
        assert len(list(out.glob(f"{stem}_0*.png"))) == 3, stem
    depth_mm = cv2.imread(str(out / "depth_mm_00002.png"), cv2.IMREAD_UNCHANGED)
    assert depth_mm.dtype == np.uint16
    # the tunnel is a few metres to tens of metres deep: the completed depth must say so where it is known
    known = depth_mm[depth_mm > 0] / 1000.0
    assert known.size > 0.5 * depth_mm.size and 0.5 < np.median(known) < 60


def test_render_refuses_a_source_without_lidar():
    proc = _teleview("render", "sim:width=160,height=90,lidar=off,duration=0.2", "-n", "1")
    assert proc.returncode != 0
    assert "needs a rig with a lidar" in (proc.stderr + proc.stdout)


def _nal_types(annexb: bytes) -> list[int]:
    """NAL unit types of an Annex-B access unit (ITU-T H.264 7.3.1: the low 5 bits after each start code)."""
    out, i = [], annexb.find(b"\x00\x00\x01")
    while i >= 0:
        out.append(annexb[i + 3] & 0x1F)
        i = annexb.find(b"\x00\x00\x01", i + 3)
    return out


def test_demo_path_through_the_transport_delivers_frames_scans_and_the_rig():
    """The live demo's site -> operator path: the site in its own process (camera node), the display node here, on
    loopback (RTP, Zenoh); the cameras' H.264 is also handed over as it arrived, for the page."""
    import time

    from teleview.sensors import Frame, Scan
    from teleview.sources.transported import TransportedSource

    src = TransportedSource("sim:seed=1,width=320,height=180,columns=256,realtime=true", ["cam_a", "cam_b"])
    chunks = []
    src.on_encoded = lambda cam, chunk: chunks.append((cam, chunk))
    try:
        assert set(src.rig.cameras) == {"cam_a", "cam_b"} and "boom" in src.rig.occluders
        got: dict[str, list] = {"cam_a": [], "cam_b": [], "lidar": []}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 6 and min(len(v) for v in got.values()) < 5:
            s = src.read(timeout_s=0.5)
            if s is not None:
                got[s.sensor].append((s, time.time_ns()))
        assert min(len(v) for v in got.values()) >= 5, {k: len(v) for k, v in got.items()}
        frame, arrived_ns = got["cam_a"][-1]
        assert isinstance(frame, Frame) and frame.image.shape == (180, 320, 3)
        # capture times are the sender's, on the Unix epoch: a frame arrives after it was captured, and soon
        assert 0 < arrived_ns - frame.capture_ns < 5e9
        caps = [f.capture_ns for f, _ in got["cam_a"]]
        assert all(b > a for a, b in zip(caps, caps[1:], strict=False))
        assert isinstance(got["lidar"][0][0], Scan) and len(got["lidar"][0][0]) > 1000
        st = src.stats()["cam_a"]
        assert st["frames"] >= 5 and st["latency_ms_median"] > 0
        # passthrough: access units with the same capture times as the decoded frames; a key frame carries SPS (7),
        # PPS (8) and an IDR slice (5), so a browser can join there
        assert src.request_key_frame("cam_a") in (True, False)
        t0 = time.monotonic()
        while time.monotonic() - t0 < 3 and not any(c.key for cam, c in chunks if cam == "cam_a"):
            time.sleep(0.1)
        mine = [c for cam, c in chunks if cam == "cam_a"]
        assert {c.capture_ns for c in mine} & set(caps)
        key = next(c for c in mine if c.key)
        assert {7, 8, 5} <= set(_nal_types(key.data)) and (key.width, key.height) == (320, 180)
        assert 5 not in _nal_types(next(c for c in mine if not c.key).data)
    finally:
        src.close()
    assert src.site.poll() is not None  # the site process ends with the source
