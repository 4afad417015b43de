"""Nodes in their own network namespaces, frames crossing veth links; faults on the link; SRT keys.

Oracles: the impairment relay's own counts of what it dropped (tests/netns.py), the delay it was told to add, the
camera's capture times (shared CLOCK_REALTIME: namespaces share the machine's clock), and the display node's JSON
log of every frame it decoded.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("gi")

from netns import Impairment, Lab, netns_usable  # noqa: E402

from teleview.transport.supervisor import Supervisor  # noqa: E402
from teleview.transport.topology import load_topology  # noqa: E402

why = netns_usable()
pytestmark = [pytest.mark.slow, pytest.mark.skipif(why is not None, reason=f"network namespaces: {why}")]
HERE = Path(__file__).resolve().parent
PORT = 5610


def topo_text(
    cam_ns, cam_addr, disp_ns, disp_addr, *, protocol="udp", key_env=None, size="320x240", disp_bind=None
):
    key = f'\npassphrase_env = "{key_env}"' if key_env else ""
    bind = f'\nbind = "{disp_bind}"' if disp_bind else ""
    return f"""
[hosts.site]
address = "{cam_addr}"
netns = "{cam_ns}"

[hosts.operator]
address = "{disp_addr}"
netns = "{disp_ns}"{bind}

[codecs.h264]
encoder = "x264enc"
bitrate_kbps = 800
keyint_frames = 25

[nodes.cam]
kind = "camera"
host = "site"
source = "pattern:{size}@25"
cameras = ["c0"]
codec = "h264"

[nodes.view]
kind = "display"
host = "operator"

[[streams]]
camera = "c0"
from = "cam"
to = "view"
port = {PORT}
protocol = "{protocol}"
latency_ms = 60{key}
"""


def read_log(path: Path) -> tuple[list[dict], dict]:
    frames, stats = [], {}
    if path.exists():
        for line in path.read_text().splitlines():
            try:
                r = json.loads(line)
            except json.JSONDecodeError:
                continue
            if r["event"] == "frame":
                frames.append(r)
            elif r["event"] == "stats":
                stats = r["stats"]
    return frames, stats


def wait_first_frame(log: Path, timeout_s: float) -> bool:
    t_end = time.monotonic() + timeout_s
    while time.monotonic() < t_end:
        if read_log(log)[0]:
            return True
        time.sleep(0.2)
    return False


def window(frames, t0_ns, a_s, b_s):
    """Frames captured between a_s and b_s seconds after t0."""
    lo, hi = t0_ns + int(a_s * 1e9), t0_ns + int(b_s * 1e9)
    return [f for f in frames if lo <= f["capture_ns"] < hi]


def med(frames) -> float:
    return float(np.median([f["latency_ms"] for f in frames])) if frames else float("nan")


def test_transport_netns_faults_loss_delay_outage(tmp_path):
    """camera ns -> router ns (impairment relay) -> display ns; 5 % loss, 20 +- 10 ms delay, a 2 s outage."""
    with Lab() as lab:
        cam, router, disp = lab.add("cam"), lab.add("router"), lab.add("disp")
        cam_a, router_a = lab.link(cam, router)
        router_b, disp_b = lab.link(router, disp)
        imp = Impairment(tmp_path / "impair.json")
        counts = tmp_path / "counts.json"
        lab.popen(
            router,
            [
                sys.executable,
                str(HERE / "netns.py"),
                "relay",
                "--listen",
                str(PORT),
                "--to",
                f"{disp_b}:{PORT}",
                "--control",
                str(imp.path),
                "--counts",
                str(counts),
                "--max-seconds",
                "60",
            ],
        )
        # the camera sends to the router's address; the relay forwards to the display's, where it listens (bind)
        path = tmp_path / "topo.toml"
        path.write_text(topo_text(cam, cam_a, disp, router_a, disp_bind=disp_b))
        topo = load_topology(path)
        sup = Supervisor(topo, ["view", "cam"], log_dir=tmp_path / "logs", restart=False)
        log = tmp_path / "logs" / "view.jsonl"
        phases = [
            (3.0, {}),
            (3.0, {"loss": 0.05}),
            (2.5, {}),
            (3.0, {"delay_ms": 20.0, "jitter_ms": 10.0}),
            (2.5, {}),
            (2.0, {"outage": True}),
            (3.0, {}),
        ]
        try:
            sup.start()
            assert wait_first_frame(log, 40), "no frame reached the display"
            t0 = time.time_ns()  # the fault timeline starts once frames flow
            for dur, setting in phases:
                imp.set(**setting)
                time.sleep(dur)
            time.sleep(0.5)
        finally:
            sup.stop()
        frames, stats = read_log(log)
        _, cam_stats = read_log(tmp_path / "logs" / "cam.jsonl")
        relay = json.loads(counts.read_text())
    # phase boundaries (s after t0): base 0-3, loss 3-6, ok 6-8.5, delay 8.5-11.5, ok 11.5-14, outage 14-16,
    # ok 16-19; "back to baseline within 2 s" looks at frames captured 2 s or more after a fault ends
    base = window(frames, t0, 1.0, 3.0)
    assert len(base) >= 25, f"baseline: only {len(base)} frames in 2 s"
    b = med(base)
    loss = window(frames, t0, 3.5, 5.5)
    assert len(loss) >= 0.5 * 2 * 25, f"5 % loss: the stream keeps going ({len(loss)} frames in 2 s)"
    assert relay["dropped_loss"] > 0
    assert stats["c0"]["lost_packets"] > 0, "the loss is counted and reported"
    # the display asks for keyframes on loss (RTCP PLI); the requests cross the router back to the camera, which
    # forces keyframes (oracles: the relay's own count of what it returned, the camera's count of what it honoured)
    assert stats["c0"]["keyframe_requests"]["sent"] > 0
    assert relay["returned"] > 0
    assert cam_stats["keyframe_requests"]["c0"]["honoured"] > 0, cam_stats.get("keyframe_requests")
    after_loss = window(frames, t0, 8.0, 8.5)
    assert after_loss and med(after_loss) <= b + 15, (
        f"after loss {med(after_loss):.1f} ms vs baseline {b:.1f}"
    )
    delayed = window(frames, t0, 9.0, 11.5)
    assert len(delayed) >= 0.8 * 2.5 * 25, f"delay: {len(delayed)} frames in 2.5 s"
    assert med(delayed) >= b + 12, f"20 ms delay shows: {med(delayed):.1f} ms vs baseline {b:.1f}"
    assert med(delayed) <= b + 60
    late = [f["latency_ms"] for f in delayed]
    assert np.median(late[-20:]) <= np.median(late[:20]) + 15, "no delay that keeps growing"
    after_delay = window(frames, t0, 13.5, 14.0)
    assert after_delay and med(after_delay) <= b + 15, f"after delay {med(after_delay):.1f} ms vs {b:.1f}"
    during = window(frames, t0, 14.3, 15.7)
    assert len(during) <= 3, f"outage: {len(during)} frames got through"
    assert relay["dropped_outage"] > 0
    after = window(frames, t0, 18.0, 19.0)
    assert len(after) >= 0.8 * 25, f"after the outage the stream resumes ({len(after)} frames in 1 s)"
    assert med(after) <= b + 15, f"latency back to baseline 2 s after the outage: {med(after):.1f} vs {b:.1f}"
    assert stats["c0"]["frames_missing"] > 0


SRT_TOPO = """
[hosts.site]
address = "{cam_a}"
netns = "{cam}"

[hosts.good]
address = "{good_a}"
netns = "{good}"

[hosts.bad]
address = "{bad_a}"
netns = "{bad}"

[codecs.h264]
encoder = "x264enc"
bitrate_kbps = 800

[nodes.cam]
kind = "camera"
host = "site"
source = "pattern:320x240@25"
cameras = ["c0"]
codec = "h264"

[nodes.good]
kind = "display"
host = "good"

[nodes.bad]
kind = "display"
host = "bad"

[[streams]]
camera = "c0"
from = "cam"
to = "good"
port = {port}
protocol = "srt"
passphrase_env = "TV_KEY_GOOD"

[[streams]]
camera = "c0"
from = "cam"
to = "bad"
port = {port}
protocol = "srt"
passphrase_env = "TV_KEY_BAD"
"""


def test_transport_netns_srt_passphrase_wrong_key_gets_nothing(tmp_path, monkeypatch):
    """One camera node sends over SRT (AES) to two displays in their own namespaces: the one holding the key gets
    the frames; the one with a wrong key gets none and the refusal is logged (by the sender, which libsrt tells)."""
    secret = "the-shared-secret-42"
    with Lab() as lab:
        cam, good, bad = lab.add("cam"), lab.add("good"), lab.add("bad")
        cam_a, good_a = lab.link(cam, good)
        _, bad_a = lab.link(cam, bad)
        path = tmp_path / "srt.toml"
        path.write_text(
            SRT_TOPO.format(cam=cam, cam_a=cam_a, good=good, good_a=good_a, bad=bad, bad_a=bad_a, port=PORT)
        )
        monkeypatch.setenv("TV_KEY_GOOD", secret)
        monkeypatch.setenv("TV_KEY_BAD", secret)
        topo = load_topology(path)
        logs = tmp_path / "logs"
        env = {
            "good": {"TV_KEY_GOOD": secret},
            "bad": {"TV_KEY_BAD": "not-the-right-key-42"},
            "cam": {"TV_KEY_GOOD": secret, "TV_KEY_BAD": secret},
        }
        sup = Supervisor(topo, ["good", "bad", "cam"], log_dir=logs, restart=False, extra_env=env)
        try:
            sup.start()
            assert wait_first_frame(logs / "good.jsonl", 40), "the display with the key gets frames"
            time.sleep(2.5)
        finally:
            sup.stop()
        good_frames, good_stats = read_log(logs / "good.jsonl")
        bad_frames, bad_stats = read_log(logs / "bad.jsonl")
        cam_log = (logs / "cam.jsonl").read_text()
    assert len(good_frames) >= 40 and good_stats["c0"]["srt_callers"] >= 1
    assert bad_frames == [], "a display without the key gets nothing"
    assert bad_stats["c0"]["srt_callers"] == 0 and bad_stats["c0"]["frames"] == 0
    assert "incorrect passphrase" in cam_log.lower(), "the refusal is logged"


SUB_SCRIPT = """
import json, sys, time
from teleview.transport.metadata import MetadataSubscriber, Security
sub = MetadataSubscriber("tlsdemo", connect=[sys.argv[1]], security=Security(**json.loads(sys.argv[2])))
ok = sub.wait_connected(5)
time.sleep(1.5)
print(json.dumps({"connected": ok, "received": sub.received}), flush=True)
sub.close()
"""


def make_certs(d: Path, ip: str) -> None:
    """A test CA and a node certificate for ``ip`` (subject alternative name), with openssl."""

    def ssl(*args):
        subprocess.run(["openssl", *args], check=True, capture_output=True, timeout=60)

    ssl(
        "req",
        "-x509",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        str(d / "ca.key"),
        "-out",
        str(d / "ca.pem"),
        "-days",
        "2",
        "-subj",
        "/CN=teleview-test-ca",
    )
    ssl(
        "req",
        "-newkey",
        "rsa:2048",
        "-nodes",
        "-keyout",
        str(d / "node.key"),
        "-out",
        str(d / "node.csr"),
        "-subj",
        "/CN=teleview-node",
    )
    (d / "ext.cnf").write_text(f"subjectAltName=IP:{ip}\n")
    ssl(
        "x509",
        "-req",
        "-in",
        str(d / "node.csr"),
        "-CA",
        str(d / "ca.pem"),
        "-CAkey",
        str(d / "ca.key"),
        "-CAcreateserial",
        "-out",
        str(d / "node.pem"),
        "-days",
        "2",
        "-extfile",
        str(d / "ext.cnf"),
    )


@pytest.mark.skipif(shutil.which("openssl") is None, reason="openssl not installed")
def test_transport_netns_metadata_tls_and_credentials(tmp_path):
    """Metadata over TLS with user/password across namespaces: the display holding the CA and the password gets
    the camera node's metadata; a client with a wrong password, or without the CA, gets nothing and logs it."""
    with Lab() as lab:
        cam, disp = lab.add("cam"), lab.add("disp")
        cam_a, disp_a = lab.link(cam, disp)
        make_certs(tmp_path, cam_a)
        (tmp_path / "users.txt").write_text("operator:s3cret-pass\n")
        text = topo_text(cam, cam_a, disp, disp_a)
        text = text.replace('cameras = ["c0"]', 'cameras = ["c0"]\nmetadata_port = 7470')
        text = (
            '[topology]\nname = "tlsdemo"\n'
            + text
            + (
                '\n[metadata]\ntls_cert = "node.pem"\ntls_key = "node.key"\ntls_root_ca = "ca.pem"\n'
                'dictionary_file = "users.txt"\nuser = "operator"\npassword_env = "TV_META_PW"\n'
            )
        )
        path = tmp_path / "topo.toml"
        path.write_text(text)
        env = {"TV_META_PW": "s3cret-pass"}
        os.environ.update(env)
        try:
            topo = load_topology(path)
        finally:
            os.environ.pop("TV_META_PW")
        logs = tmp_path / "logs"
        sup = Supervisor(
            topo, ["view", "cam"], log_dir=logs, restart=False, extra_env={"view": env, "cam": env}
        )
        ep = f"tls/{cam_a}:7470"
        bad = {
            "wrong_password": {
                "tls_root_ca": str(tmp_path / "ca.pem"),
                "user": "operator",
                "password": "guess",
            },
            "no_ca": {"user": "operator", "password": "s3cret-pass"},
        }
        outs = {}
        try:
            sup.start()
            assert wait_first_frame(logs / "view.jsonl", 40)
            procs = {
                k: lab.popen(
                    disp,
                    [sys.executable, "-c", SUB_SCRIPT, ep, json.dumps(v)],
                    stdout=subprocess.PIPE,
                    stderr=subprocess.PIPE,
                    text=True,
                )
                for k, v in bad.items()
            }
            for k, p in procs.items():
                out, err = p.communicate(timeout=60)
                outs[k] = (json.loads(out.strip().splitlines()[-1]), err)
        finally:
            sup.stop()
        _, stats = read_log(logs / "view.jsonl")
    assert stats["c0"]["metadata_received"] > 20, "the display with the CA and the password gets the metadata"
    for k, (res, err) in outs.items():
        assert res == {"connected": False, "received": 0}, k
        assert "no camera node connected" in err, k  # the refusal is logged
