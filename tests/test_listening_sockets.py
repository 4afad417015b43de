"""Nothing listens beyond what the user asked for.

The demo, started as users start it (`teleview demo`, console on loopback, its simulated site in a child process
sending over teleview's transport), and the nodes of a topology started by `teleview stream up`'s supervisor: every
listening TCP socket and every bound UDP socket of each process (and of its children) is listed from the kernel's
tables (psutil reads /proc/PID/net and matches the process's socket inodes) and must be on loopback (demo) or on
the address the topology gives the node's host (127.0.0.2/3/4 here: loopback aliases, so nothing leaves this
machine). Before the fix the demo's Zenoh session listened on [::] and its RTP and RTCP sockets on 0.0.0.0.
"""

from __future__ import annotations

import ipaddress
import json
import os
import signal
import socket
import subprocess
import sys
import time
from pathlib import Path

import psutil
import pytest

pytestmark = pytest.mark.slow


def bound_sockets(pid: int) -> list[tuple[int, str, str, int]]:
    """(pid, 'tcp'|'udp', local address, port) of every listening TCP and bound UDP socket of ``pid`` and its
    children."""
    try:
        root = psutil.Process(pid)
        procs = [root, *root.children(recursive=True)]
    except psutil.NoSuchProcess:
        return []
    out = []
    for p in procs:
        try:
            conns = p.net_connections(kind="inet")
        except (psutil.NoSuchProcess, psutil.AccessDenied):
            continue
        for c in conns:
            if not c.laddr or c.laddr.port == 0:
                continue
            if c.type == socket.SOCK_STREAM and c.status == psutil.CONN_LISTEN:
                out.append((p.pid, "tcp", c.laddr.ip, c.laddr.port))
            elif c.type == socket.SOCK_DGRAM:
                out.append((p.pid, "udp", c.laddr.ip, c.laddr.port))
    return out


def is_loopback(ip: str) -> bool:
    a = ipaddress.ip_address(ip.split("%")[0])
    mapped = getattr(a, "ipv4_mapped", None)
    return a.is_loopback or (mapped is not None and mapped.is_loopback)


def free_tcp_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_listening_sockets_the_helper_sees_a_socket_on_every_interface():
    """The oracle can fail: a UDP socket on 0.0.0.0 and a TCP listener on :: in a child are reported as such."""
    code = (
        "import socket, time\n"
        "u = socket.socket(socket.AF_INET, socket.SOCK_DGRAM); u.bind(('0.0.0.0', 0))\n"
        "t = socket.socket(socket.AF_INET6); t.bind(('::', 0)); t.listen()\n"
        "print('ready', flush=True); time.sleep(30)\n"
    )
    parent = subprocess.Popen(
        [sys.executable, "-c", f"import subprocess, sys; subprocess.run([sys.executable, '-c', {code!r}])"],
        stdout=subprocess.PIPE,
    )
    try:
        t_end = time.monotonic() + 20
        found = []
        while time.monotonic() < t_end and len(found) < 2:
            found = [s for s in bound_sockets(parent.pid) if not is_loopback(s[2])]
            time.sleep(0.1)
        assert {(s[1], s[2]) for s in found} == {("udp", "0.0.0.0"), ("tcp", "::")}
        assert all(s[0] != parent.pid for s in found)  # they belong to the child
    finally:
        for c in psutil.Process(parent.pid).children(recursive=True):
            c.kill()
        parent.kill()
        parent.wait(5)


def _stop(proc: subprocess.Popen) -> None:
    kids = []
    try:
        kids = psutil.Process(proc.pid).children(recursive=True)
    except psutil.NoSuchProcess:
        pass
    if proc.poll() is None:
        proc.send_signal(signal.SIGINT)
        try:
            proc.wait(30)
        except subprocess.TimeoutExpired:
            proc.kill()
            proc.wait(5)
    for k in kids:  # the site is the demo's child: it must not outlive it
        try:
            k.wait(10)
        except psutil.TimeoutExpired:
            k.kill()
        except psutil.NoSuchProcess:
            pass


def test_listening_sockets_the_loopback_demo_listens_on_loopback_only(tmp_path):
    port = free_tcp_port()
    out = tmp_path / "demo.txt"
    with open(out, "w") as f:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teleview.cli.main",
                "demo",
                "--duration",
                "240",
                "--port",
                str(port),
                "--width",
                "320",
                "--height",
                "180",
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
            env={**os.environ, "COLUMNS": "120"},
        )
    try:
        # the console is up once the site has sent its rig (a first start compiles kernels: minutes)
        t_end = time.monotonic() + 400
        while time.monotonic() < t_end and "console at" not in out.read_text():
            assert proc.poll() is None, out.read_text()[-3000:]
            time.sleep(0.5)
        assert "console at" in out.read_text(), out.read_text()[-3000:]
        # then watch for a while: the site opens its senders' sockets with its first frames
        seen: set[tuple[int, str, str, int]] = set()
        t_end = time.monotonic() + 20
        site_udp = False
        while time.monotonic() < t_end:
            seen |= set(bound_sockets(proc.pid))
            site_udp = any(s[1] == "udp" and s[0] != proc.pid for s in seen)
            if site_udp and time.monotonic() > t_end - 15:
                break
            time.sleep(0.25)
        assert proc.poll() is None, out.read_text()[-3000:]
    finally:
        _stop(proc)
    pids = {s[0] for s in seen}
    # the test saw what it checks: the console's web port, the display's RTP sockets, the site (a child) with its
    # metadata listener and its senders' sockets
    assert (proc.pid, "tcp", "127.0.0.1", port) in seen, seen
    assert sum(1 for s in seen if s[0] == proc.pid and s[1] == "udp") >= 2, seen
    assert len(pids) == 2 and site_udp, seen
    assert any(s[0] != proc.pid and s[1] == "tcp" for s in seen), seen
    wide = sorted(s for s in seen if not is_loopback(s[2]))
    assert not wide, f"sockets of a loopback demo on other interfaces (pid, proto, address, port): {wide}"


def test_listening_sockets_the_console_on_loopback_listens_on_loopback_only(tmp_path):
    port = free_tcp_port()
    out = tmp_path / "console.txt"
    with open(out, "w") as f:
        proc = subprocess.Popen(
            [
                sys.executable,
                "-m",
                "teleview.cli.main",
                "console",
                "--source",
                "sim:width=320,height=180,columns=256",
                "--duration",
                "240",
                "--port",
                str(port),
            ],
            stdout=f,
            stderr=subprocess.STDOUT,
        )
    try:
        t_end = time.monotonic() + 400
        while time.monotonic() < t_end and "console at" not in out.read_text():
            assert proc.poll() is None, out.read_text()[-3000:]
            time.sleep(0.5)
        assert "console at" in out.read_text(), out.read_text()[-3000:]
        seen: set[tuple[int, str, str, int]] = set()
        for _ in range(12):
            seen |= set(bound_sockets(proc.pid))
            time.sleep(0.25)
        assert proc.poll() is None, out.read_text()[-3000:]
    finally:
        _stop(proc)
    assert (proc.pid, "tcp", "127.0.0.1", port) in seen, seen
    wide = sorted(s for s in seen if not is_loopback(s[2]))
    assert not wide, f"sockets of a loopback console on other interfaces (pid, proto, address, port): {wide}"


TOPO = """\
[topology]
name = "bind-test"

[hosts.site]
address = "127.0.0.3"

[hosts.relay]
address = "127.0.0.4"

[hosts.operator]
address = "127.0.0.2"

[nodes.cam]
kind = "camera"
host = "site"
source = "pattern:320x240@25"
cameras = ["c0", "c1"]
metadata_port = {meta}

[nodes.cloud]
kind = "cloud"
host = "relay"

[nodes.view]
kind = "display"
host = "operator"

[[streams]]
camera = "c0"
from = "cam"
to = "cloud"
port = {p0}

[[streams]]
camera = "c0"
from = "cloud"
to = "view"
port = {p1}

[[streams]]
camera = "c1"
from = "cam"
to = "view"
port = {p2}
protocol = "srt"
"""


def _frames(log: Path) -> dict[str, int]:
    counts: dict[str, int] = {}
    if log.exists():
        for line in log.read_text().splitlines():
            try:
                rec = json.loads(line)
            except json.JSONDecodeError:
                continue
            if rec.get("event") == "frame":
                counts[rec["camera"]] = counts.get(rec["camera"], 0) + 1
    return counts


def test_listening_sockets_each_topology_node_binds_only_its_hosts_address(tmp_path):
    """Three hosts on three loopback addresses; UDP and SRT streams, a cloud hop, Zenoh metadata: each node's
    sockets are all on its own host's address, and frames still arrive over both streams."""
    pytest.importorskip("gi")
    from test_transport_loopback import free_ports

    from teleview.transport.gst import element_available
    from teleview.transport.supervisor import Supervisor
    from teleview.transport.topology import load_topology

    if not element_available("srtsink"):
        pytest.skip("GStreamer's SRT elements are not installed")
    p0, p1, p2, meta = free_ports(4)
    path = tmp_path / "topo.toml"
    path.write_text(TOPO.format(p0=p0, p1=p1, p2=p2, meta=meta))
    topo = load_topology(path)
    sup = Supervisor(topo, list(topo.nodes), log_dir=tmp_path / "logs", restart=False)
    expected = {"cam": "127.0.0.3", "cloud": "127.0.0.4", "view": "127.0.0.2"}
    seen: dict[str, set] = {n: set() for n in expected}
    log = tmp_path / "logs" / "view.jsonl"
    try:
        sup.start()
        t_end = time.monotonic() + 60
        while time.monotonic() < t_end:
            for n, p in sup.procs.items():
                seen[n] |= set(bound_sockets(p.pid))
            got = _frames(log)
            if got.get("c0", 0) >= 10 and got.get("c1", 0) >= 10:
                break
            time.sleep(0.25)
        for n, p in sup.procs.items():
            seen[n] |= set(bound_sockets(p.pid))
            assert p.poll() is None, f"node {n} exited with {p.returncode}"
    finally:
        sup.stop()
    elsewhere = {n: sorted(s for s in seen[n] if s[2] != addr) for n, addr in expected.items()}
    assert not any(elsewhere.values()), f"sockets not on the node's host address: {elsewhere}"
    # each node was seen with its sockets: the display's RTP and SRT listeners, the cloud's receiver, the camera's
    # metadata listener and senders
    assert any(s[3] == p1 for s in seen["view"]) and any(s[3] == p2 for s in seen["view"]), seen["view"]
    assert any(s[3] == p0 for s in seen["cloud"]), seen["cloud"]
    assert any(s[1] == "tcp" and s[3] == meta for s in seen["cam"]), seen["cam"]
    assert sum(1 for s in seen["cam"] if s[1] == "udp") >= 2, seen["cam"]
    got = _frames(log)
    assert got.get("c0", 0) >= 10 and got.get("c1", 0) >= 10, got


def test_listening_sockets_a_sender_binds_its_own_address_or_the_one_toward_its_peers():
    from teleview.transport.addresses import sender_address, source_address

    assert (
        sender_address("127.0.0.3", ["127.0.0.4", "127.0.0.1"]) == "127.0.0.3"
    )  # a loopback alias: held by lo
    assert sender_address(None, ["127.0.0.4"]) == source_address(["127.0.0.4"]) == "127.0.0.1"
    assert sender_address("0.0.0.0", ["127.0.0.1"]) == "0.0.0.0"  # every interface, asked for
    assert sender_address(None, []) == "0.0.0.0"
