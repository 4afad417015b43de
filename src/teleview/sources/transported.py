"""A source seen through teleview's transport, all on this machine: the demo's site-to-operator path.

The site runs in its own process, as it would on the machine: ``teleview node site`` with the simulator's cameras
(H.264 over RTP/UDP on loopback, scans and the rig over Zenoh). This process is the operator's display node
(decode for the views, capture times from the RTP header extension), and whatever consumes the display's Source
(the console) forwards the cameras' H.264 as it arrived. Ports are picked free at start, so several demos can run
side by side. Both ends listen on 127.0.0.1 only (RTP, RTCP, Zenoh): nothing of the transport is reachable from
another machine.
"""

from __future__ import annotations

import os
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

from teleview.errors import UserError
from teleview.rig import Rig
from teleview.sensors import Source


def _free_port(kind: int) -> int:
    with socket.socket(socket.AF_INET, kind) as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def demo_topology(cameras: list[str], source: str = "sim") -> str:
    """A one-machine topology text: one camera node 'site' for ``cameras`` of ``source`` (a source spec), one
    display node 'operator'."""
    meta = _free_port(socket.SOCK_STREAM)
    lines = [
        "[topology]",
        'name = "teleview-demo"',
        "",
        "[hosts.local]",
        'address = "127.0.0.1"',
        "",
        "[nodes.site]",
        'kind = "camera"',
        'host = "local"',
        f"source = {source!r}".replace("'", '"'),
        f"cameras = [{', '.join(repr(c).replace(chr(39), chr(34)) for c in cameras)}]",
        f"metadata_port = {meta}",
        "",
        "[nodes.operator]",
        'kind = "display"',
        'host = "local"',
        "",
    ]
    ports = set()
    for cam in cameras:
        port = _free_port(socket.SOCK_DGRAM)
        while port in ports or port + 1 in ports:
            port = _free_port(socket.SOCK_DGRAM)
        ports.update((port, port + 1))
        lines += [
            "[[streams]]",
            f'camera = "{cam}"',
            'from = "site"',
            'to = "operator"',
            f"port = {port}",
            "",
        ]
    return "\n".join(lines)


class SiteError(UserError, RuntimeError):
    """The site process did not start or did not answer; the text says what it printed."""


class TransportedSource(Source):
    """A source seen through the transport: ``site_source`` (a source spec, e.g. ``sim:realtime=true``) is sent by a
    camera node in its own process and received here by a display node.

    ``read()`` gives the display's frames (capture times as the camera node sent them, Unix-epoch ns) and the
    lidar scans that came over the metadata channel. ``stats()`` is the display's (latency, loss, drops). The
    cameras' H.264 is handed over as it arrived (``passthrough``, ``on_encoded``, ``request_key_frame``).
    ``rig``: the site's rig, fetched over the metadata channel (``fallback_rig`` when the site never answers).
    """

    passthrough = True

    def __init__(
        self,
        site_source: str,
        cameras: list[str],
        fallback_rig: Rig | None = None,
        start_timeout_s: float = 120.0,
    ):
        from teleview.transport.gst import init
        from teleview.transport.nodes import build_node
        from teleview.transport.topology import parse_topology

        init()
        text = demo_topology(cameras, site_source)
        topo = parse_topology(text, "<demo topology>")
        self._dir = tempfile.TemporaryDirectory(prefix="teleview-demo-")
        path = Path(self._dir.name) / "topology.toml"
        path.write_text(text)
        self._log = open(Path(self._dir.name) / "site.log", "w+b")  # noqa: SIM115 - closed in close()
        # the site may take a minute on its first start (kernel compilation): no warning before the start timeout
        self.display = build_node(topo, "operator", passthrough=True, connect_wait_s=start_timeout_s)
        # the site is its own process (its own interpreter and threads), as on the machine; it dies with us
        self.site = subprocess.Popen(
            [sys.executable, "-m", "teleview.cli.main", "node", "site", "--topology", str(path), "--quiet"],
            stdout=self._log,
            stderr=subprocess.STDOUT,
            env={**os.environ, "PYTHONUNBUFFERED": "1"},
        )
        rig = None
        deadline = time.monotonic() + start_timeout_s
        while rig is None and time.monotonic() < deadline:
            if self.site.poll() is not None:
                self.close()
                raise SiteError(f"the simulated site exited ({self.site.returncode}): {self._site_output()}")
            rig = self.display.fetch_rig(timeout_s=1.0)
        if rig is None and fallback_rig is None:
            self.close()
            raise SiteError(
                f"the simulated site sent no rig within {start_timeout_s:.0f} s: {self._site_output()}"
            )
        self.rig = rig or fallback_rig
        self.display.rig = self.rig

    def _site_output(self) -> str:
        self._log.flush()
        self._log.seek(0)
        lines = self._log.read().decode(errors="replace").strip().splitlines()
        return " | ".join(lines[-3:]) or "(nothing printed)"

    @property
    def inputs(self):
        return self.display.inputs

    @property
    def on_encoded(self):
        return self.display.on_encoded

    @on_encoded.setter
    def on_encoded(self, fn) -> None:
        self.display.on_encoded = fn

    def request_key_frame(self, camera: str) -> bool:
        return self.display.request_key_frame(camera)

    @property
    def finished(self) -> bool:
        return self.site.poll() is not None

    def streams(self):
        return self.display.streams()

    def read(self, timeout_s=None):
        return self.display.read(timeout_s=timeout_s)

    def stats(self) -> dict:
        return self.display.stats()

    def close(self) -> None:
        if self.site.poll() is None:
            self.site.terminate()
            try:
                self.site.wait(timeout=10)
            except subprocess.TimeoutExpired:
                self.site.kill()
                self.site.wait()
        self.display.close()
        self._log.close()
        self._dir.cleanup()
