"""``display:TOPOLOGY`` as a source: what a transport display node receives (frames, scans, the camera nodes' rig)
goes into any command, the console's and the immersive page's too. The camera node runs in its own process, as on
a machine, on loopback."""

from __future__ import annotations

import subprocess
import sys
import time

import pytest

from teleview.sensors import Frame, Scan
from teleview.sources import SourceSpecError, open_source
from teleview.sources.transported import demo_topology


@pytest.fixture
def site(tmp_path):
    text = demo_topology(["cam_a", "cam_b"], "sim:seed=1,width=320,height=180,columns=256,realtime=true")
    path = tmp_path / "topology.toml"
    path.write_text(text)
    log = open(tmp_path / "site.log", "w+b")  # noqa: SIM115
    proc = subprocess.Popen(
        [sys.executable, "-m", "teleview.cli.main", "node", "site", "--topology", str(path), "--quiet"],
        stdout=log,
        stderr=subprocess.STDOUT,
    )
    yield path
    proc.terminate()
    try:
        proc.wait(timeout=10)
    except subprocess.TimeoutExpired:
        proc.kill()
    log.close()


def test_a_display_node_is_a_source_with_the_sites_rig_frames_and_scans(site):
    src = open_source(f"display:{site}")
    try:
        assert set(src.rig.cameras) == {"cam_a", "cam_b"} and "boom" in src.rig.occluders  # the sim's rig
        got = {"cam_a": 0, "cam_b": 0, "lidar": 0}
        t0 = time.monotonic()
        while time.monotonic() - t0 < 10 and min(got.values()) < 3:
            s = src.read(timeout_s=0.5)
            if isinstance(s, Frame):
                assert s.image.shape == (180, 320, 3)
                got[s.camera] += 1
            elif isinstance(s, Scan):
                got["lidar"] += 1
        assert min(got.values()) >= 3, got
    finally:
        src.close()


def test_record_takes_a_display_node(site, tmp_path):
    from typer.testing import CliRunner

    from teleview.cli.main import app

    out = tmp_path / "live.mcap"
    res = CliRunner().invoke(app, ["record", f"display:{site}", "-o", str(out), "--frames", "20"])
    assert res.exit_code == 0, res.output
    from teleview.sensors.mcap_io import McapSource

    rec = McapSource(out)
    assert set(rec.rig.cameras) == {"cam_a", "cam_b"}
    assert sum(1 for _ in rec) == 20


def test_display_specs_that_cannot_work_are_one_line(tmp_path, monkeypatch):
    import teleview.sources as sources

    with pytest.raises(SourceSpecError, match="no such topology file"):
        open_source(f"display:{tmp_path / 'nope.toml'}")
    with pytest.raises(SourceSpecError, match="needs a topology file"):
        open_source("display:")
    text = demo_topology(["cam_a"], "sim")
    path = tmp_path / "t.toml"
    path.write_text(text)
    with pytest.raises(SourceSpecError, match="the one option is node=NAME"):
        open_source(f"display:{path},speed=3")
    with pytest.raises(SourceSpecError, match=r"no display node 'site'; its display nodes: \['operator'\]"):
        open_source(f"display:{path},node=site")
    monkeypatch.setattr(sources, "DISPLAY_RIG_WAIT_S", 1.0)
    t0 = time.monotonic()
    with pytest.raises(
        SourceSpecError, match=r"got no rig from the camera nodes within 1 s \(start them first"
    ):
        open_source(f"display:{path}")  # nothing runs the camera node
    assert time.monotonic() - t0 < 10
    path.write_text("\n".join(line for line in text.splitlines() if not line.startswith("metadata_port")))
    with pytest.raises(SourceSpecError, match="no camera node of it has a metadata_port"):
        open_source(f"display:{path}")
