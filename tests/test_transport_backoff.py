"""`teleview stream up`'s supervisor with a node that always fails: the restart delays double up to their cap, it
gives up after the stated number of quick failures, names the node and its last stderr line, and exits non-zero
(2 when the node said its configuration is wrong). Small timing constants keep it quick; the real command's
defaults are pinned against its --help text.
"""

from __future__ import annotations

import os
import subprocess
import sys
import threading
import time

import pytest

from teleview.transport import supervisor as sv
from teleview.transport.supervisor import NodeFailed, Supervisor
from teleview.transport.topology import parse_topology

TOPO = """\
[hosts.local]
address = "127.0.0.1"

[nodes.cam]
kind = "camera"
host = "local"
source = "pattern:64x48@5"
cameras = ["c0"]

[nodes.view]
kind = "display"
host = "local"

[[streams]]
camera = "c0"
from = "cam"
to = "view"
port = 5990
"""


def _topo(tmp_path):
    path = tmp_path / "topo.toml"
    path.write_text(TOPO)
    return parse_topology(TOPO, str(path), check_installed=False)


def stand_in(code: int, message: str, *, lives_s: float = 0.0, fail: set[str] = frozenset({"cam"})):
    """A node command for the supervisor: nodes in ``fail`` print ``message`` on stderr and exit with ``code``
    after ``lives_s``; the others run until stopped."""

    def command(topo, name, *, log_path=None, extra=None):
        if name in fail:
            body = (
                f"import sys, time; time.sleep({lives_s}); print('starting'); "
                f"print('a line before', file=sys.stderr); print({message!r}, file=sys.stderr); "
                f"print('  an indented line that continues it', file=sys.stderr); sys.exit({code})"
            )
        else:
            body = "import time; time.sleep(60)"
        return [sys.executable, "-c", body]

    return command


def test_transport_backoff_a_node_that_always_fails_backs_off_and_gives_up(tmp_path, capfd):
    sup = Supervisor(
        _topo(tmp_path),
        ["cam", "view"],
        restart_delay_s=0.05,
        max_restart_delay_s=0.2,
        quick_failure_s=5.0,
        max_quick_failures=6,
        command=stand_in(1, "RuntimeError: the camera is unplugged"),
    )
    t0 = time.monotonic()
    with pytest.raises(NodeFailed) as info:
        sup.run(threading.Event(), duration_s=30)
    elapsed = time.monotonic() - t0
    # delays double from 0.05 s and stop at the 0.2 s cap; the sixth quick failure ends it
    assert sup.delays["cam"] == [0.05, 0.1, 0.2, 0.2, 0.2]
    assert sup.restarts["cam"] == 5 and sup.restarts["view"] == 0
    assert 0.75 <= elapsed < 20
    err = info.value
    assert err.node == "cam" and err.returncode == 1 and not err.user_error
    assert str(err) == (
        "node cam failed 6 times in a row, each within 5 s of its start (last exit code 1): "
        "RuntimeError: the camera is unplugged"
    )
    # every node was stopped, the healthy one too
    assert all(p.poll() is not None for p in sup.procs.values())
    # the node's stderr went on to ours as it came
    assert capfd.readouterr().err.count("a line before") == 6


def test_transport_backoff_a_node_that_ran_long_is_restarted_at_the_first_delay(tmp_path):
    # each run lasts longer than quick_failure_s: no failure is quick, so it is never given up and never slowed
    sup = Supervisor(
        _topo(tmp_path),
        ["cam"],
        restart_delay_s=0.05,
        max_restart_delay_s=1.0,
        quick_failure_s=0.2,
        max_quick_failures=2,
        command=stand_in(1, "boom", lives_s=0.3),
    )
    sup.run(threading.Event(), duration_s=2.5)
    assert sup.failed is None
    assert len(sup.delays["cam"]) >= 3 and set(sup.delays["cam"]) == {0.05}


def test_transport_backoff_a_configuration_error_is_not_restarted(tmp_path):
    sup = Supervisor(
        _topo(tmp_path),
        ["cam", "view"],
        restart_delay_s=0.05,
        command=stand_in(2, "error: topo.toml:3: host 'local': bad address"),
    )
    with pytest.raises(NodeFailed) as info:
        sup.run(threading.Event(), duration_s=20)
    assert sup.restarts["cam"] == 0 and sup.delays["cam"] == []
    assert info.value.user_error and info.value.returncode == 2
    assert str(info.value) == (
        "node cam exited with a configuration error (exit code 2): topo.toml:3: host 'local': bad address"
    )


def test_transport_backoff_without_restart_a_failed_node_still_fails_the_run(tmp_path):
    sup = Supervisor(_topo(tmp_path), ["cam"], restart=False, command=stand_in(3, "died"))
    with pytest.raises(NodeFailed) as info:
        sup.run(threading.Event(), duration_s=20)
    assert info.value.returncode == 3 and "died" in str(info.value)


def test_transport_backoff_help_states_the_policy_the_supervisor_applies():
    proc = subprocess.run(
        [sys.executable, "-m", "teleview.cli.main", "stream", "up", "--help"],
        capture_output=True,
        text=True,
        timeout=120,
        env={**os.environ, "COLUMNS": "300"},
    )
    assert proc.returncode == 0, proc.stderr
    text = " ".join(proc.stdout.replace("│", " ").split())
    for phrase in (
        f"after {sv.RESTART_DELAY_S:g} s",
        f"up to {sv.MAX_RESTART_DELAY_S:g} s",
        f"within {sv.QUICK_FAILURE_S:g} s of its start",
        f"after {sv.MAX_QUICK_FAILURES} quick failures",
        "code 1 (2 for a configuration error)",
    ):
        assert phrase in text, (phrase, text)


@pytest.mark.slow
def test_transport_backoff_stream_up_exits_2_on_a_node_with_a_bad_address(tmp_path):
    """The real command: the host names an address this machine does not have (a documentation address): the
    node says so in one line and exits 2, and `stream up` gives up on it at once with exit code 2."""
    from teleview.transport.addresses import local_addresses

    foreign = next(
        (a for a in ("203.0.113.77", "198.51.100.77", "192.0.2.77") if a not in local_addresses()), None
    )
    if foreign is None:
        pytest.skip("every documentation address is on this machine")
    path = tmp_path / "topo.toml"
    path.write_text(TOPO.replace('address = "127.0.0.1"', f'address = "127.0.0.1"\nbind = "{foreign}"'))
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "teleview.cli.main",
            "stream",
            "up",
            str(path),
            "--host",
            "local",
            "--duration",
            "60",
        ],
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert proc.returncode == 2, proc.stderr
    last = proc.stderr.strip().splitlines()[-1]
    assert last.startswith("error: node view exited with a configuration error (exit code 2): ")
    assert f"cannot listen on {foreign}" in last and "Traceback" not in proc.stderr
