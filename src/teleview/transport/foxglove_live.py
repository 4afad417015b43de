"""Live streams to Foxglove: a Foxglove SDK WebSocket server that the console's streams are published on.

Open it in the Foxglove app (Open connection -> Foxglove WebSocket -> ``ws://127.0.0.1:PORT``). The topics follow
the MCAP recordings (docs/recording.md), so one Foxglove layout opens a recording and the live console alike:

===========================  ==================================  ================================================
topic                        schema                              content
===========================  ==================================  ================================================
``/<stream>/video``          ``foxglove.CompressedVideo``        every camera and derived view (augmented,
                                                                 novel_behind, ...): ``format`` h264, Annex B,
                                                                 one access unit per message, as encoded for the
                                                                 page; ``frame_id`` = stream; timestamp = capture
``/<lidar>/points``          ``foxglove.PointCloud``             the recordings' encoding: x, y, z, intensity
                                                                 (float32), time_offset_ns (float64), beam and
                                                                 column (int16) when the lidar has them, in the
                                                                 lidar frame (``frame_id`` = lidar)
``/tf``                      ``foxglove.FrameTransforms``        ``rig`` to every camera and lidar; sent when a
                                                                 client subscribes and once a second
``/teleview/stats``          JSON                                the console's stats panel, once a second
===========================  ==================================  ================================================

Message log times are capture times (wall clock ns) for video and points, the time of sending for ``/tf`` and the
stats. The server binds 127.0.0.1 unless told otherwise, advertises no capabilities (clients can subscribe, not
publish, call services or set parameters), and keeps at most :data:`BACKLOG_MESSAGES` messages per client (the SDK
drops the oldest for a client that falls behind). A bad sample never raises into the caller: it is counted per
topic (:meth:`FoxgloveLive.counts`, also in the stats) and logged.

The Foxglove SDK (``foxglove-sdk``, teleview's ``[foxglove]`` extra) is imported only when a server starts.
"""

from __future__ import annotations

import collections
import errno
import json
import logging
import math
import re
import threading
import time
from collections.abc import Callable, Iterable
from typing import TYPE_CHECKING, Any

from teleview.errors import UserError
from teleview.sensors.mcap_io import (
    ROOT_FRAME,
    TF_TOPIC,
    point_cloud_bytes,
    point_cloud_schema,
    points_topic,
    video_topic,
)

if TYPE_CHECKING:
    from teleview.rig import Rig
    from teleview.sensors import Scan

    from .h264_encoder import EncodedChunk

log = logging.getLogger(__name__)

__all__ = ["FoxgloveLive", "FoxgloveListenError", "require_sdk", "STATS_TOPIC", "BACKLOG_MESSAGES"]

#: the console's stats (JSON), once a second
STATS_TOPIC = "/teleview/stats"
#: messages kept per client before the SDK drops the oldest: about two seconds of the demo's streams, and a bound
#: on the memory a slow client can hold (a point cloud is about 1 MB)
BACKLOG_MESSAGES = 128
#: how often /tf and the stats are sent (s)
TICK_S = 1.0
#: a bad sample is logged the first time on its topic and then every this many
_LOG_EVERY = 100


class FoxgloveListenError(UserError, ValueError):
    """The Foxglove server cannot listen where it was asked to (the port in use, an address this machine lacks)."""


def require_sdk() -> None:
    """Import the Foxglove SDK now (a command checks before it opens its source): ModuleNotFoundError for
    ``foxglove`` without teleview's ``[foxglove]`` extra, which the command line turns into one line naming it."""
    import foxglove  # noqa: F401


def _stamp(t_ns: int):
    from foxglove.messages import Timestamp

    t_ns = int(t_ns)
    if t_ns < 0:
        raise ValueError(f"timestamp {t_ns} ns is before 1970")
    sec, nsec = divmod(t_ns, 1_000_000_000)
    return Timestamp(sec, nsec)


def _finite(value: Any) -> Any:
    """``value`` (nested dicts, lists, numbers) with every non-finite float as None, so it is valid JSON."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {str(k): _finite(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_finite(v) for v in value]
    return value


class FoxgloveLive:
    """A Foxglove WebSocket server for one rig's live streams (module docstring). ``streams``: the video streams to
    advertise at once (any other is advertised at its first chunk). ``stats()``: the snapshot sent on
    :data:`STATS_TOPIC` once a second (None: no stats). ``on_video_subscribe(stream)``: called when a client
    subscribes to a stream's video (ask the encoder for a key frame there, so the client need not wait for one).

    ``port`` 0 picks a free port; :attr:`port` and :attr:`url` say which. Raises :class:`FoxgloveListenError` when
    it cannot listen. Every ``publish_*`` returns whether the message went out (False: nobody subscribes, the
    bridge is closed, or the sample was bad and counted)."""

    def __init__(
        self,
        rig: Rig,
        streams: Iterable[str] = (),
        host: str = "127.0.0.1",
        port: int = 8765,
        stats: Callable[[], dict] | None = None,
        on_video_subscribe: Callable[[str], None] | None = None,
        name: str = "teleview",
        tick_s: float = TICK_S,
        backlog_messages: int = BACKLOG_MESSAGES,
    ):
        import foxglove
        from foxglove.channels import CompressedVideoChannel, FrameTransformsChannel

        self.rig = rig
        self.host = host
        self._stats = stats
        self._on_video_subscribe = on_video_subscribe
        self._tick_s = float(tick_s)
        self._video_channel = CompressedVideoChannel
        self._lock = threading.Lock()
        self._published: collections.Counter = collections.Counter()
        self._bad: collections.Counter = collections.Counter()
        self._closed = False
        self._wake = threading.Event()
        self._tf_due = threading.Event()
        self._context = foxglove.Context()
        self._video: dict[str, Any] = {}
        self._points: dict[str, Any] = {}
        self._tf = FrameTransformsChannel(TF_TOPIC, context=self._context)
        self._stats_channel = foxglove.Channel(STATS_TOPIC, context=self._context) if stats else None
        for stream in streams:
            self._video_for(stream)
        for lidar in rig.lidars:
            self._points_for(lidar)
        try:
            self._server = foxglove.start_server(
                name=name,
                host=host,
                port=int(port),
                server_listener=_Listener(self),
                context=self._context,
                message_backlog_size=int(backlog_messages),
            )
        except RuntimeError as exc:  # the SDK's: "FoxgloveError: Failed to bind port: ... (os error N)"
            text = str(exc)
            busy = f"os error {errno.EADDRINUSE})" in text
            reason = re.sub(r"\s*\(os error \d+\)", "", text.rpartition(": ")[2])
            raise FoxgloveListenError(
                f"cannot listen on {host}:{port} for Foxglove: {reason}"
                + (" (another program uses the port: pass another --foxglove port)" if busy else "")
            ) from None
        self.port: int = int(self._server.port)
        self._ticker = threading.Thread(target=self._tick_loop, name="foxglove-live", daemon=True)
        self._ticker.start()

    @property
    def url(self) -> str:
        host = f"[{self.host}]" if ":" in self.host else self.host
        return f"ws://{host}:{self.port}"

    # -- channels ---------------------------------------------------------------------------------------------
    def _channel(self, table: dict, key: str, make):
        """``table[key]``, made once by ``make()`` (publishers on several threads ask for it)."""
        ch = table.get(key)
        if ch is None:
            with self._lock:
                ch = table.get(key)
                if ch is None:
                    ch = table[key] = make()
        return ch

    def _video_for(self, stream: str):
        return self._channel(
            self._video,
            stream,
            lambda: self._video_channel(
                video_topic(stream), context=self._context, metadata={"teleview.stream": stream}
            ),
        )

    def _points_for(self, lidar: str):
        def make():
            from foxglove import Channel, Schema

            # the scans' one encoding (recordings and the transport's metadata use it too)
            schema = Schema(name="foxglove.PointCloud", encoding="protobuf", data=point_cloud_schema())
            return Channel(
                points_topic(lidar),
                schema=schema,
                message_encoding="protobuf",
                context=self._context,
                metadata={"teleview.lidar": lidar},
            )

        return self._channel(self._points, lidar, make)

    def topics(self) -> list[str]:
        """Every topic advertised so far."""
        with self._lock:
            video = [video_topic(s) for s in self._video]
            points = [points_topic(n) for n in self._points]
        return [*video, *points, TF_TOPIC] + ([STATS_TOPIC] if self._stats_channel is not None else [])

    # -- counting ---------------------------------------------------------------------------------------------
    def _sent(self, topic: str) -> bool:
        with self._lock:
            self._published[topic] += 1
        return True

    def _dropped(self, topic: str, what: str, exc: BaseException) -> bool:
        with self._lock:
            self._bad[topic] += 1
            n = self._bad[topic]
        if n == 1 or n % _LOG_EVERY == 0:
            log.warning("Foxglove: dropped a bad %s on %s (%s); %d dropped there so far", what, topic, exc, n)
        return False

    def counts(self) -> dict:
        """Messages sent and bad samples dropped, per topic."""
        with self._lock:
            return {"published": dict(self._published), "bad": dict(self._bad)}

    # -- publishing -------------------------------------------------------------------------------------------
    def publish_chunk(self, stream: str, chunk: EncodedChunk) -> bool:
        """One H.264 access unit of ``stream`` (Annex B, ``chunk.capture_ns`` on the wall clock) as
        ``foxglove.CompressedVideo`` on ``/<stream>/video``."""
        if self._closed:
            return False
        topic = video_topic(stream if isinstance(stream, str) else "?")
        try:
            ch = self._video_for(str(stream))
            if not ch.has_sinks():
                return False
            from foxglove.messages import CompressedVideo

            data = bytes(chunk.data)
            if not data:
                raise ValueError("empty access unit")
            t_ns = int(chunk.capture_ns)
            ch.log(
                CompressedVideo(timestamp=_stamp(t_ns), frame_id=str(stream), data=data, format="h264"),
                log_time=t_ns,
            )
        except Exception as exc:  # a bad chunk is dropped and counted, never raised into the pipeline
            return self._dropped(topic, "video chunk", exc)
        return self._sent(topic)

    def publish_scan(self, scan: Scan, capture_ns: int | None = None) -> bool:
        """One lidar sweep as ``foxglove.PointCloud`` on ``/<lidar>/points`` in the lidar frame (the recordings'
        encoding, :func:`~teleview.sensors.mcap_io.point_cloud_bytes`). ``capture_ns``: its time on the wall clock
        (default: the scan's own ``capture_ns``)."""
        if self._closed:
            return False
        lidar = getattr(scan, "lidar", None)
        topic = points_topic(lidar if isinstance(lidar, str) else "?")
        try:
            ch = self._points_for(str(scan.lidar))
            if not ch.has_sinks():
                return False
            t_ns = int(scan.capture_ns if capture_ns is None else capture_ns)
            msg = point_cloud_bytes(scan, t_ns)
            ch.log(msg, log_time=t_ns)
        except Exception as exc:
            return self._dropped(topic, "scan", exc)
        return self._sent(topic)

    def publish_transforms(self) -> bool:
        """The rig's static frames as ``foxglove.FrameTransforms`` on ``/tf``: ``rig`` to each camera
        (``rig_from_camera``) and lidar (``rig_from_lidar``), each the pose of the child in the parent."""
        if self._closed:
            return False
        try:
            from foxglove.messages import FrameTransform, FrameTransforms, Quaternion, Vector3
            from scipy.spatial.transform import Rotation

            t_ns = time.time_ns()
            stamp = _stamp(t_ns)
            poses = [(n, s.rig_from_camera) for n, s in self.rig.cameras.items()]
            poses += [(n, s.rig_from_lidar) for n, s in self.rig.lidars.items()]
            transforms = []
            for name, parent_from_child in poses:
                x, y, z = (float(v) for v in parent_from_child[:3, 3])
                qx, qy, qz, qw = (float(v) for v in Rotation.from_matrix(parent_from_child[:3, :3]).as_quat())
                transforms.append(
                    FrameTransform(
                        timestamp=stamp,
                        parent_frame_id=ROOT_FRAME,
                        child_frame_id=name,
                        translation=Vector3(x=x, y=y, z=z),
                        rotation=Quaternion(x=qx, y=qy, z=qz, w=qw),
                    )
                )
            self._tf.log(FrameTransforms(transforms=transforms), log_time=t_ns)
        except Exception as exc:
            return self._dropped(TF_TOPIC, "transform", exc)
        return self._sent(TF_TOPIC)

    def publish_stats(self, snapshot: dict | None = None) -> bool:
        """``snapshot`` (default: ``stats()``) with this server's counts added, as JSON on ``/teleview/stats``."""
        if self._closed or self._stats_channel is None:
            return False
        try:
            if not self._stats_channel.has_sinks():
                return False
            snap = dict(self._stats() if snapshot is None else snapshot)
            snap["foxglove"] = self.counts()
            text = json.dumps(_finite(snap), allow_nan=False, default=str)
            self._stats_channel.log(text.encode(), log_time=time.time_ns())
        except Exception as exc:
            return self._dropped(STATS_TOPIC, "stats snapshot", exc)
        return self._sent(STATS_TOPIC)

    # -- the once-a-second sender -----------------------------------------------------------------------------
    def _tick_loop(self) -> None:
        next_tick = time.monotonic()
        while not self._closed:
            self._wake.wait(max(0.0, next_tick - time.monotonic()))
            self._wake.clear()
            if self._closed:
                return
            if self._tf_due.is_set():
                self._tf_due.clear()
                self.publish_transforms()
            now = time.monotonic()
            if now >= next_tick:
                self.publish_transforms()
                self.publish_stats()
                next_tick = max(next_tick + self._tick_s, now)

    def _subscribed(self, topic: str) -> None:
        """A client subscribed to ``topic`` (called on the SDK's thread: nothing slow here)."""
        if topic == TF_TOPIC:  # a late joiner gets the rig's frames at once, as if /tf were latched
            self._tf_due.set()
            self._wake.set()
            return
        if self._on_video_subscribe is None or not topic.endswith("/video"):
            return
        stream = topic[1 : -len("/video")]
        if stream in self._video:
            try:
                self._on_video_subscribe(stream)
            except Exception:
                log.exception("Foxglove: on_video_subscribe(%r) failed", stream)

    # -- lifecycle --------------------------------------------------------------------------------------------
    def close(self) -> None:
        """Stop sending and stop the server (its clients are disconnected). Closing twice is harmless."""
        if self._closed:
            return
        self._closed = True
        self._wake.set()
        if self._ticker.is_alive() and self._ticker is not threading.current_thread():
            self._ticker.join(timeout=5)
        try:
            self._server.stop()
        except Exception:
            log.exception("Foxglove: stopping the server failed")

    def __enter__(self) -> FoxgloveLive:
        return self

    def __exit__(self, *exc) -> None:
        self.close()


class _Listener:
    """The SDK's server listener: subscriptions only (the server advertises no other capability)."""

    def __init__(self, live: FoxgloveLive):
        self._live = live

    def on_subscribe(self, client, channel) -> None:
        self._live._subscribed(channel.topic)

    def on_unsubscribe(self, client, channel) -> None:
        return None
