"""Cloud node: receive a camera's RTP stream, relay it as is or transcode it, and fan it out to many subscribers.

One pipeline per incoming camera: network -> jitter buffer -> depayload -> parse -> tee; one branch per output
group: 'relay' (re-payload the same H.264, no decode) or a transcode (decode, scale, re-encode at another bitrate or
resolution). The capture time rides through: depayloader and decoder keep the meta, the payloader writes it again.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field

from . import capture_time
from .addresses import sender_address
from .camera_node import _probe, rtp_ssrc
from .gst import init
from .guard import RtpGuard
from .keyframes import FeedbackSocket, KeyframeRequester, force_keyframe
from .pipelines import (
    RX_QUEUE_FRAMES,
    Codec,
    Link,
    add_capture_time_extension,
    decoder_desc,
    encoder_desc,
    receiver_src_desc,
    sink_desc,
)
from .runner import Running

__all__ = ["CloudNode", "Route", "Transcode"]

log = logging.getLogger("teleview.transport.cloud")


@dataclass(frozen=True)
class Transcode:
    """Re-encode to this size (pixels; None keeps the input's) and codec."""

    width: int | None = None
    height: int | None = None
    codec: Codec = Codec()


@dataclass(frozen=True)
class Route:
    """One camera through the cloud: where it comes in, and (output link, transcode or None for relay) pairs."""

    camera: str
    input: Link
    outputs: list[tuple[Link, Transcode | None]] = field(default_factory=list)


def route_desc(route: Route, decoder: Codec = Codec(), bind: str | None = None) -> tuple[str, list[str]]:
    """The pipeline description of one route and the names of its payloaders (branch i: ``pay{i}``, its UDP
    sink ``net{i}``, and when it transcodes ``dec{i}`` and ``enc{i}``); the outputs' sockets bind to ``bind``."""
    groups: dict[Transcode | None, list[Link]] = {}
    for link, tc in route.outputs:
        groups.setdefault(tc, []).append(link)
    branches, pays = [], []
    for i, (tc, links) in enumerate(groups.items()):
        pay = f"pay{i}"
        pays.append(pay)
        if tc is None:
            chain = ""
        else:
            scale = ""
            if tc.width and tc.height:
                scale = f"videoscale ! video/x-raw,width={tc.width},height={tc.height} ! "
            chain = f"{decoder_desc(decoder, f'dec{i}')} ! {scale}{encoder_desc(tc.codec, f'enc{i}')} ! "
        branches.append(
            f"{chain}rtph264pay name={pay} pt=96 config-interval=-1 aggregate-mode=zero-latency mtu=1200 "
            f"! {sink_desc(links, f'net{i}', bind)}"
        )
    head = receiver_src_desc(route.input, parse=False)
    if len(branches) == 1:
        return f"{head} ! {branches[0]}", pays
    # each branch behind its own queue (a slow transcode never holds up a relay); frames it drops are counted
    # (``receiver_dropped``) like the receiver queue's
    body = " ".join(
        f"t. ! queue name=tq{i} max-size-buffers={RX_QUEUE_FRAMES} max-size-bytes=0 max-size-time=0 "
        f"leaky=downstream ! {b}"
        for i, b in enumerate(branches)
    )
    return f"{head} ! tee name=t {body}", pays


class CloudNode:
    """Run every route; ``stage_log`` gets 'cloud_in' (depayloaded) and 'cloud_out' (before each payloader).

    Each route receives on its input's address only; ``bind_address``: the local address the outputs send from (its
    host's address in a topology; None: the address this machine sends to the subscribers from)."""

    def __init__(
        self,
        routes: list[Route],
        *,
        decoder: Codec = Codec(),
        name: str = "cloud",
        stage_log=None,
        bind_address: str | None = None,
    ):
        self.routes, self.decoder, self.name, self.stage_log = list(routes), decoder, name, stage_log
        self.bind_address = bind_address
        self._pipes: dict[str, Running] = {}
        self.receiver_dropped: dict[str, int] = {}
        self._guards: dict[str, RtpGuard] = {}
        #: per camera: RTCP PLI to the camera node on loss (and on the subscribers' requests when relaying)
        self._keyframes: dict[str, KeyframeRequester] = {}
        #: per (camera, branch): the socket each output sends from, where subscribers' requests come back
        self._feedback: dict[tuple[str, int], FeedbackSocket] = {}

    def _overrun(self, cam: str) -> None:
        self.receiver_dropped[cam] = self.receiver_dropped.get(cam, 0) + 1
        if cam in self._keyframes:
            self._keyframes[cam].request("overrun")

    def _downstream_request(self, cam: str, pipeline, branch: int, transcode: bool) -> None:
        """A subscriber asked for a keyframe: a transcoding branch makes one, a relay asks the camera."""
        if transcode:
            force_keyframe(pipeline.get_by_name(f"enc{branch}"))
        elif cam in self._keyframes:
            self._keyframes[cam].request("downstream")

    def start(self) -> CloudNode:
        init()
        for route in self.routes:
            bind = sender_address(self.bind_address, [lk.host for lk, _ in route.outputs])
            desc, pays = route_desc(route, self.decoder, bind)

            def setup(pipeline, pays=pays, cam=route.camera, route=route, bind=bind):
                for p in pays:
                    add_capture_time_extension(pipeline, p)
                # exact capture times on every hop: undo this hop's 1 ns truncation before re-sending
                capture_time.restore_on(pipeline.get_by_name("depay"))
                pipeline.get_by_name("rxq").connect("overrun", lambda _q, c=cam: self._overrun(c))
                for i in range(len(pays)):
                    tq = pipeline.get_by_name(f"tq{i}")
                    if tq is not None:
                        tq.connect("overrun", lambda _q, c=cam: self._overrun(c))
                self._guards[cam] = RtpGuard.on(pipeline)
                if route.input.protocol == "udp":
                    self._keyframes[cam] = KeyframeRequester(
                        pipeline.get_by_name("depay"),
                        self._guards[cam],
                        f"{self.name}-{cam}",
                        bind_address=route.input.host,
                    )
                for i, p in enumerate(pays):
                    net = pipeline.get_by_name(f"net{i}")
                    if net is None or net.get_factory().get_name() != "multiudpsink":
                        continue
                    tc = pipeline.get_by_name(f"enc{i}") is not None
                    fb = FeedbackSocket(
                        f"{self.name}-{cam}-{i}",
                        lambda c=cam, pl=pipeline, i=i, tc=tc: self._downstream_request(c, pl, i, tc),
                        ssrc=lambda pl=pipeline, p=p: rtp_ssrc(pl.get_by_name(p)),
                        bind_address=bind,
                    )
                    fb.attach(net)
                    self._feedback[(cam, i)] = fb
                if self.stage_log is not None:
                    _probe(pipeline.get_by_name("depay"), "cloud_in", cam, self.stage_log)
                    for p in pays:
                        _probe(
                            pipeline.get_by_name(p),
                            "cloud_out",
                            cam,
                            self.stage_log,
                            pad="sink",
                        )

            self._pipes[route.camera] = Running(desc, f"{self.name}-{route.camera}", setup)
            log.info(
                "%s: %s in on %s:%d, out to %s",
                self.name,
                route.camera,
                route.input.protocol,
                route.input.port,
                ", ".join(
                    f"{lk.host}:{lk.port}" + (" (transcode)" if tc else "") for lk, tc in route.outputs
                ),
            )
        return self

    def stop(self) -> None:
        for p in self._pipes.values():
            p.stop()
        self._pipes.clear()
        for k in self._keyframes.values():
            k.close()
        for fb in self._feedback.values():
            fb.close()

    def __enter__(self):
        return self.start()

    def __exit__(self, *exc):
        self.stop()

    def stats(self) -> dict:
        out = {}
        for cam, pipe in self._pipes.items():
            st = pipe.element("jb").get_property("stats")
            out[cam] = {
                "lost_packets": int(st.get_value("num-lost") or 0),
                "receiver_dropped": self.receiver_dropped.get(cam, 0),
                "bad_packets": dict(self._guards[cam].counts) if cam in self._guards else {},
                "keyframe_requests_sent": self._keyframes[cam].stats() if cam in self._keyframes else None,
                "keyframe_requests_received": {
                    i: dict(fb.counts) for (c, i), fb in self._feedback.items() if c == cam
                },
                "errors": list(pipe.errors),
            }
        return out
