"""Network namespaces for transport tests: created, linked by veth pairs, always removed; and a UDP impairment
relay (loss, delay with jitter, outage) for the links between them.

This kernel has no ``sch_netem`` qdisc (``tc qdisc add ... netem`` fails with "Specified qdisc kind is unknown"),
so faults are made by :func:`relay_main`, run inside a router namespace between two nodes: every datagram really
crosses two veth links; the relay drops each with probability ``loss`` (seeded), holds it ``delay_ms`` plus a
uniform jitter in ``[-jitter_ms, +jitter_ms]`` (so packets reorder, as with netem), or drops all while ``outage``.
The test changes the impairment by rewriting a small JSON file the relay polls every 20 ms; the relay writes its
counts (forwarded, dropped) to a JSON file twice a second.

Only addresses in 10.211.0.0/16 inside the test's own namespaces are used; nothing leaves the machine.
Run as root. ``python tests/netns.py relay --listen PORT --to HOST:PORT --control FILE --counts FILE``.
"""

from __future__ import annotations

import argparse
import heapq
import json
import os
import random
import shutil
import socket
import subprocess
import time
from pathlib import Path

__all__ = ["Lab", "netns_usable", "relay_main"]


def _ip(*args: str, check: bool = True) -> subprocess.CompletedProcess:
    return subprocess.run(["ip", *args], capture_output=True, text=True, check=check, timeout=20)


def netns_usable() -> str | None:
    """None when this process may create namespaces and veth pairs, else why not."""
    if os.geteuid() != 0:
        return "needs root"
    if shutil.which("ip") is None:
        return "iproute2 'ip' not installed"
    name = f"tvprobe{os.getpid()}"
    try:
        r = _ip("netns", "add", name, check=False)
        if r.returncode != 0:
            return f"ip netns add failed: {r.stderr.strip()}"
        return None
    finally:
        _ip("netns", "del", name, check=False)


class Lab:
    """Namespaces named ``tv<pid>_<name>``; ``link(a, b)`` joins two with a veth pair and returns their addresses.

    Use as a context manager: every namespace (and with it every veth end and process socket in it) is deleted on
    exit, on failure too; processes started with :meth:`popen` are killed first.
    """

    def __init__(self):
        self.tag = f"tv{os.getpid() % 100000}"
        self.ns: list[str] = []
        self.procs: list[subprocess.Popen] = []
        self._links = 0

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()

    def add(self, name: str) -> str:
        full = f"{self.tag}_{name}"
        _ip("netns", "add", full)
        self.ns.append(full)
        _ip("-n", full, "link", "set", "lo", "up")
        return full

    def link(self, a: str, b: str) -> tuple[str, str]:
        """A veth pair between namespaces ``a`` and ``b`` (full names); returns (address in a, address in b)."""
        k = self._links
        self._links += 1
        if k > 250:
            raise RuntimeError("too many links")
        da, db = f"{self.tag}a{k}"[-15:], f"{self.tag}b{k}"[-15:]
        _ip("link", "add", da, "type", "veth", "peer", "name", db)
        _ip("link", "set", da, "netns", a)
        _ip("link", "set", db, "netns", b)
        aa, ab = f"10.211.{k}.1", f"10.211.{k}.2"
        _ip("-n", a, "addr", "add", f"{aa}/24", "dev", da)
        _ip("-n", b, "addr", "add", f"{ab}/24", "dev", db)
        _ip("-n", a, "link", "set", da, "up")
        _ip("-n", b, "link", "set", db, "up")
        return aa, ab

    def popen(self, ns: str, argv: list[str], **kw) -> subprocess.Popen:
        p = subprocess.Popen(["ip", "netns", "exec", ns, *argv], **kw)
        self.procs.append(p)
        return p

    def close(self) -> None:
        for p in self.procs:
            if p.poll() is None:
                p.kill()
            try:
                p.wait(5)
            except subprocess.TimeoutExpired:
                pass
        for ns in reversed(self.ns):
            pids = _ip("netns", "pids", ns, check=False).stdout.split()
            for pid in pids:  # anything still inside was started by this test (ip netns exec children)
                try:
                    os.kill(int(pid), 9)
                except (ProcessLookupError, ValueError):
                    pass
            _ip("netns", "del", ns, check=False)
        self.ns.clear()


class Impairment:
    """The relay's settings, written to the control file the relay polls."""

    def __init__(self, path: Path):
        self.path = Path(path)
        self.set()

    def set(
        self, loss: float = 0.0, delay_ms: float = 0.0, jitter_ms: float = 0.0, outage: bool = False
    ) -> None:
        tmp = self.path.with_suffix(".tmp")
        tmp.write_text(
            json.dumps({"loss": loss, "delay_ms": delay_ms, "jitter_ms": jitter_ms, "outage": outage})
        )
        os.replace(tmp, self.path)


def relay_main(argv: list[str] | None = None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--listen", type=int, required=True)
    ap.add_argument("--to", required=True)
    ap.add_argument("--control", type=Path, required=True)
    ap.add_argument("--counts", type=Path, required=True)
    ap.add_argument("--seed", type=int, default=5)
    ap.add_argument("--max-seconds", type=float, default=120.0)
    a = ap.parse_args(argv)
    host, port = a.to.rsplit(":", 1)
    rx = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)
    rx.setsockopt(socket.SOL_SOCKET, socket.SO_RCVBUF, 1 << 22)
    rx.bind(("0.0.0.0", a.listen))
    rx.settimeout(0.002)
    rng = random.Random(a.seed)
    cfg = {"loss": 0.0, "delay_ms": 0.0, "jitter_ms": 0.0, "outage": False}
    # what the receiver sends back (RTCP keyframe requests) goes to the sender unimpaired, from the same socket,
    # like a NAT or a router: the receiver answers the address the video comes from
    counts = {"forwarded": 0, "dropped_loss": 0, "dropped_outage": 0, "returned": 0}
    sender = None
    held: list[tuple[float, int, bytes]] = []
    n = 0
    t_end = time.monotonic() + a.max_seconds
    next_poll = next_dump = 0.0
    while time.monotonic() < t_end:
        now = time.monotonic()
        if now >= next_poll:
            try:
                cfg = json.loads(a.control.read_text())
            except (OSError, json.JSONDecodeError):
                pass
            next_poll = now + 0.02
        if now >= next_dump:
            a.counts.write_text(json.dumps(counts))
            next_dump = now + 0.5
        try:
            pkt, addr = rx.recvfrom(65536)
        except TimeoutError:
            pkt = addr = None
        now = time.monotonic()
        if pkt is not None and addr[0] == host:
            if sender is not None:
                rx.sendto(pkt, sender)
                counts["returned"] += 1
        elif pkt is not None:
            sender = addr
            if cfg["outage"]:
                counts["dropped_outage"] += 1
            elif rng.random() < cfg["loss"]:
                counts["dropped_loss"] += 1
            else:
                d = cfg["delay_ms"] + rng.uniform(-cfg["jitter_ms"], cfg["jitter_ms"])
                n += 1
                heapq.heappush(held, (now + max(d, 0.0) / 1e3, n, pkt))
        while held and held[0][0] <= now:
            _, _, p = heapq.heappop(held)
            rx.sendto(p, (host, int(port)))
            counts["forwarded"] += 1
    a.counts.write_text(json.dumps(counts))


if __name__ == "__main__":
    import sys

    if len(sys.argv) > 1 and sys.argv[1] == "relay":
        relay_main(sys.argv[2:])
