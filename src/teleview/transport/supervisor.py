"""Start the nodes of a topology as processes on this machine (``teleview stream up``), restart those that die
(backing off), and give up on one that keeps failing.

Receivers start first (display, then cloud, then camera nodes). A host with ``netns = "NAME"`` runs its nodes
inside that network namespace (``ip netns exec``), so one machine can hold several "hosts" whose traffic really
crosses interfaces.
"""

from __future__ import annotations

import ipaddress
import logging
import os
import subprocess
import sys
import threading
import time
from dataclasses import dataclass
from pathlib import Path

from .topology import Topology

__all__ = ["NodeFailed", "Supervisor", "local_hosts", "node_command"]

log = logging.getLogger("teleview.transport.supervisor")
_ORDER = {"display": 0, "cloud": 1, "camera": 2}
#: a dead node's first restart waits this long; each further quick failure doubles it, up to MAX_RESTART_DELAY_S
RESTART_DELAY_S = 0.5
MAX_RESTART_DELAY_S = 10.0
#: a node that dies within this long of its start failed quickly; MAX_QUICK_FAILURES in a row and we give up
QUICK_FAILURE_S = 10.0
MAX_QUICK_FAILURES = 5


def local_hosts(topo: Topology) -> set[str]:
    """Hosts of the topology that are this machine: loopback, a local interface address, or an existing netns."""
    import psutil

    mine = {a.address for addrs in psutil.net_if_addrs().values() for a in addrs}
    out = set()
    for name, h in topo.hosts.items():
        if h.netns:
            if Path("/run/netns", h.netns).exists():
                out.add(name)
        elif ipaddress.ip_address(h.bind_address).is_loopback or h.bind_address in mine:
            out.add(name)
    return out


def node_command(topo: Topology, name: str, *, log_path: Path | None = None, extra: list[str] | None = None):
    """The argv that runs node ``name`` (inside its host's network namespace when it has one)."""
    cmd = [sys.executable, "-m", "teleview.cli.main", "node", name, "--topology", str(topo.path), "--quiet"]
    if log_path is not None:
        cmd += ["--log", str(log_path)]
    cmd += list(extra or [])
    ns = topo.hosts[topo.nodes[name].host].netns
    if ns:
        cmd = ["ip", "netns", "exec", ns] + cmd
    return cmd


@dataclass(eq=False)
class NodeFailed(RuntimeError):
    """The supervisor gave up on a node: it kept failing, or failed with a configuration error.

    ``user_error``: the node's own exit code (2) said the cause is the user's input (the topology, its source or
    an option), so restarting cannot help; ``last_line``: the last line it wrote to stderr."""

    node: str
    returncode: int
    reason: str
    last_line: str
    user_error: bool

    def __str__(self) -> str:
        said = self.last_line.removeprefix("error: ") or "(it printed nothing)"
        return f"node {self.node} {self.reason}: {said}"


class Supervisor:
    """Processes for ``names``; with ``restart`` a node that dies comes back after a delay that starts at
    ``restart_delay_s`` and doubles with each quick failure up to ``max_restart_delay_s``.

    A failure is quick when the node died within ``quick_failure_s`` of its start; a run longer than that resets the
    count and the delay. After ``max_quick_failures`` quick failures in a row, or at once when a node exits with
    code 2 (the node's way of saying its configuration is wrong), the supervisor gives up: :meth:`run` stops every
    node and raises :class:`NodeFailed` naming the node and the last line it wrote to stderr. Each node's stderr
    is passed on to ours as it comes.
    """

    def __init__(
        self,
        topo: Topology,
        names: list[str],
        *,
        log_dir: Path | None = None,
        restart: bool = True,
        restart_delay_s: float = RESTART_DELAY_S,
        max_restart_delay_s: float = MAX_RESTART_DELAY_S,
        quick_failure_s: float = QUICK_FAILURE_S,
        max_quick_failures: int = MAX_QUICK_FAILURES,
        extra_args: dict[str, list[str]] | None = None,
        extra_env: dict[str, dict[str, str]] | None = None,
        command=None,
    ):
        self.topo = topo
        self.names = sorted(names, key=lambda n: _ORDER[topo.nodes[n].kind])
        self.log_dir = Path(log_dir) if log_dir else None
        self.restart, self.restart_delay_s = restart, restart_delay_s
        self.max_restart_delay_s, self.quick_failure_s = max_restart_delay_s, quick_failure_s
        self.max_quick_failures = max_quick_failures
        self.extra_args = extra_args or {}
        #: environment additions per node (for example its SRT passphrase variable)
        self.extra_env = extra_env or {}
        #: the argv that runs a node (default :func:`node_command`); tests put a stand-in here
        self.command = command or node_command
        self.procs: dict[str, subprocess.Popen] = {}
        self.restarts: dict[str, int] = {n: 0 for n in self.names}
        #: per node: the delay (s) before each restart so far, in order
        self.delays: dict[str, list[float]] = {n: [] for n in self.names}
        #: per node: the last line it wrote to stderr
        self.last_line: dict[str, str] = {}
        #: set when the supervisor gave up on a node
        self.failed: NodeFailed | None = None
        self._started_at: dict[str, float] = {}
        self._quick: dict[str, int] = {n: 0 for n in self.names}
        self._restart_at: dict[str, float] = {}
        self._readers: dict[str, threading.Thread] = {}
        self._said: dict[str, str] = {}

    def start_node(self, name: str) -> subprocess.Popen:
        lp = self.log_dir / f"{name}.jsonl" if self.log_dir else None
        if self.log_dir:
            self.log_dir.mkdir(parents=True, exist_ok=True)
        env = dict(os.environ, **self.extra_env.get(name, {}))
        proc = subprocess.Popen(
            self.command(self.topo, name, log_path=lp, extra=self.extra_args.get(name)),
            env=env,
            stderr=subprocess.PIPE,
        )
        self.last_line.pop(name, None)  # what this run says
        self._said.pop(name, None)
        t = threading.Thread(
            target=self._pass_on, args=(name, proc.stderr), name=f"stderr-{name}", daemon=True
        )
        t.start()
        self._readers[name] = t
        self.procs[name] = proc
        self._started_at[name] = time.monotonic()
        log.info("started node %s (pid %d)", name, proc.pid)
        return proc

    def _pass_on(self, name: str, pipe) -> None:
        """Copy a node's stderr to ours, line by line, keeping its last line that says something: the last one
        not indented (a traceback ends with the exception's line; an indented line continues a message), else the
        last non-empty one."""
        out = getattr(sys.stderr, "buffer", None)
        for raw in iter(pipe.readline, b""):
            line = raw.decode(errors="replace").rstrip()
            if line.strip():
                if not line[:1].isspace():
                    self._said[name] = line[:500]
                self.last_line[name] = self._said.get(name) or line.strip()[:500]
            try:
                if out is not None:
                    out.write(raw)
                    out.flush()
                else:
                    sys.stderr.write(raw.decode(errors="replace"))
            except (OSError, ValueError):  # our stderr went away: keep reading so the node never blocks
                pass
        pipe.close()

    def start(self, ready_timeout_s: float = 30.0) -> Supervisor:
        """Start receivers, wait until each says it is listening (its log's 'ready' line; 1 s without a log
        folder), then start the senders, so no frame goes to a port nobody listens on yet."""
        receivers = [n for n in self.names if self.topo.nodes[n].kind != "camera"]
        self._offsets = {}
        for n in receivers:
            if self.log_dir is not None:  # a reused log folder: only what this start writes counts
                p = self.log_dir / f"{n}.jsonl"
                self._offsets[n] = p.stat().st_size if p.exists() else 0
            self.start_node(n)
        t_end = time.monotonic() + ready_timeout_s
        if self.log_dir is None:
            time.sleep(1.0 if receivers else 0.0)
        else:
            for n in receivers:
                while time.monotonic() < t_end and not self._ready(n):
                    if self.procs[n].poll() is not None:
                        break
                    time.sleep(0.05)
        for n in self.names:
            if n not in receivers:
                self.start_node(n)
        return self

    def _ready(self, name: str) -> bool:
        path = self.log_dir / f"{name}.jsonl"
        try:
            with open(path, "rb") as f:
                f.seek(self._offsets.get(name, 0))
                return b'"event":"ready"' in f.read()
        except OSError:
            return False

    def poll(self) -> None:
        """Notice nodes that died and schedule their restart (when ``restart``), start those that are due, and give
        up (``failed``) on a node that keeps failing. Never waits."""
        now = time.monotonic()
        for n, p in list(self.procs.items()):
            if self.failed is not None:
                return
            if n in self._restart_at:
                if now >= self._restart_at[n]:
                    del self._restart_at[n]
                    self.restarts[n] += 1
                    self.start_node(n)
                continue
            code = p.poll()
            if code is None or not self.restart:
                continue
            self._readers[n].join(timeout=1.0)  # its last lines
            lived_s = now - self._started_at.get(n, now)
            self._quick[n] = self._quick[n] + 1 if lived_s < self.quick_failure_s else 0
            if code == 2:
                self._give_up(n, code, "exited with a configuration error (exit code 2)")
                return
            if self._quick[n] >= self.max_quick_failures:
                self._give_up(
                    n,
                    code,
                    f"failed {self._quick[n]} times in a row, each within {self.quick_failure_s:g} s of its "
                    f"start (last exit code {code})",
                )
                return
            delay = min(self.restart_delay_s * 2 ** max(self._quick[n] - 1, 0), self.max_restart_delay_s)
            self.delays[n].append(delay)
            self._restart_at[n] = now + delay
            log.warning(
                "node %s exited with %s after %.1f s: restarting in %.1f s (%s)",
                n,
                code,
                lived_s,
                delay,
                self.last_line.get(n, "it printed nothing"),
            )

    def _give_up(self, name: str, code: int, reason: str) -> None:
        self.failed = NodeFailed(name, code, reason, self.last_line.get(name, ""), code == 2)

    def run(self, stop, duration_s: float | None = None) -> None:
        """Run until ``stop`` is set or ``duration_s`` passes; raises :class:`NodeFailed` when it gave up on a node
        (every node is stopped first). Without ``restart`` it also ends when every node has exited."""
        self.start()
        t_end = None if duration_s is None else time.monotonic() + duration_s
        try:
            while not stop.is_set() and (t_end is None or time.monotonic() < t_end):
                self.poll()
                if self.failed is not None:
                    break
                if not self.restart and all(p.poll() is not None for p in self.procs.values()):
                    bad = [n for n, p in self.procs.items() if p.returncode != 0]
                    if bad:
                        self._readers[bad[0]].join(timeout=1.0)
                        code = self.procs[bad[0]].returncode
                        self._give_up(bad[0], code, f"exited with code {code} (not restarted: --no-restart)")
                    break
                stop.wait(min(0.2, self.restart_delay_s))
        finally:
            self.stop()
        if self.failed is not None:
            raise self.failed

    def stop(self, timeout_s: float = 5.0) -> None:
        """SIGTERM every node (cameras first), then SIGKILL what is left after ``timeout_s``."""
        for n in reversed(self.names):
            p = self.procs.get(n)
            if p is not None and p.poll() is None:
                p.terminate()
        deadline = time.monotonic() + timeout_s
        for p in self.procs.values():
            try:
                p.wait(max(deadline - time.monotonic(), 0.1))
            except subprocess.TimeoutExpired:
                p.kill()
                p.wait(2)
