"""The immersive console mode: a stereo pair's video on per-eye projection spheres, depth-aiding AR (A1, A2, A3)
drawn per eye, WebXR for a headset and a desktop preview (side by side, anaglyph) without one. The pair is the
remote task's (the default, and the study mode's) or a live rig's (:func:`make_immersive` with ``source``: the
rig's stereo pair, the AR placed from its live depth, see :mod:`teleview.immersive.live`).

The server is the console's (:class:`~teleview.console.server.ConsoleServer`: loopback by default, token otherwise,
the same 24-byte chunk header) with its own page, its own control messages
(:mod:`teleview.immersive.control`) and one extra text message before each stereo frame's chunk (one side-by-side stream, ``stereo``)::

    {"type": "frame", "capture_us": ..., "viewpoint": ..., "applied_seq": ..., "vehicle": {...},
     "anchors": {"left": {"offset_in_sphere_m": [x, y, z], "pixel": [u, v]}, "right": {...}}, "xyz_m": [...],
     "grid": {...}, ...}

three.js is served from the repository's ``node_modules`` (installed by ``make node``), never from a CDN.
"""

from __future__ import annotations

import collections
import json
import os
import statistics
import time
from pathlib import Path

from aiohttp import web

from teleview.errors import UserError
from teleview.immersive.control import CONTROL_TYPES, TaskControlError, parse_task_control
from teleview.immersive.live import LiveStereo, StereoPairError, StereoPairSource, stereo_pair
from teleview.immersive.remote import RemoteTask, TaskSource
from teleview.sensors import Source

from .engine import ConsoleEngine
from .server import ConsoleServer

__all__ = [
    "ImmersiveServer",
    "make_immersive",
    "serve_immersive",
    "THREE_MODULE",
    "PlanMismatch",
    "check_plan",
    "load_study_session",
    "StereoPairError",
]

STATIC = (Path(__file__).parent / "static" / "immersive").resolve()


#: the copy of three.js the package carries (three.js r170, MIT: vendor/three.LICENSE beside it)
VENDORED_THREE_MODULE = STATIC / "vendor" / "three.module.js"


def _three_module() -> Path:
    """three.js: from ``$TELEVIEW_NODE_MODULES`` when set; else a repository checkout's ``node_modules`` (``make
    node``) when it has one; else the copy inside the installed package."""
    env = os.environ.get("TELEVIEW_NODE_MODULES")
    if env:
        return Path(env) / "three" / "build" / "three.module.js"
    checkout = Path(__file__).resolve().parents[3] / "node_modules" / "three" / "build" / "three.module.js"
    return checkout if checkout.is_file() else VENDORED_THREE_MODULE


THREE_MODULE = _three_module()


class _NoViews:
    """The immersive mode computes no extra views: the engine encodes the two eyes only."""

    streams: dict = {}
    augmentations: dict = {}
    novel_views: dict = {}


class ImmersiveServer(ConsoleServer):
    """Serve a :class:`RemoteTask` through a :class:`ConsoleEngine` running a :class:`TaskSource`. A page that falls
    behind skips to key frames (flow control, as on the console) but stays on the full tier: its projection spheres
    are laid out for the stereo stream's own size."""

    low_tier_allowed = False
    control_types = CONTROL_TYPES
    parse_errors = (TaskControlError,)
    # the page renders every display frame in WebGL (software GL without a GPU): its acks wait for that, so it
    # skips only once its backlog is older than a few of its own display frames
    backlog_s = 0.5
    key_backlog_s = 1.0

    def __init__(
        self,
        engine: ConsoleEngine,
        task: RemoteTask | LiveStereo,
        host="127.0.0.1",
        port=8090,
        token=None,
        session=None,
        allow_hosts: tuple[str, ...] = (),
    ):
        super().__init__(engine, host, port, token, allow_hosts)
        self.task = task
        #: a StudySession in study mode (``teleview qoe run``), else None
        self.session = session
        self.control_accepted = collections.Counter()
        self.last_error: str | None = None
        self.page_report: dict[str, list[float]] = {}

    # -- files ------------------------------------------------------------------------------------------------
    static_root = STATIC

    def _file(self, relative: str) -> web.StreamResponse:
        if relative == "vendor/three.module.js":
            if not THREE_MODULE.is_file():
                raise web.HTTPNotFound(
                    text=f"404: three.js is not installed at {THREE_MODULE}: run `make node` (npm ci)\n"
                )
            return self._send_file(THREE_MODULE)
        if relative.startswith("common/"):  # the modules shared with the console page
            return self._send_file(self._find(ConsoleServer.static_root, relative))
        return super()._file(relative)

    # -- messages ---------------------------------------------------------------------------------------------
    def _hello(self) -> dict:
        return {
            "type": "hello",
            "streams": [self.engine.stats[n].as_dict() for n in self.stream_names],
            "codec": "avc1.42E01F",
            "task": self.task.hello(),
            "study": None if self.session is None else self.session.step(),
        }

    def _broadcast(self, body: dict) -> None:
        text = json.dumps(body)
        for client in list(self.clients):
            if not client.queue.full():
                client.queue.put_nowait(text)

    def _study_step(self) -> None:
        self._broadcast({"type": "study_step", **self.session.step()})

    async def _study(self, client, ctl) -> None:
        from teleview.immersive.session import SessionError

        s = self.session
        try:
            if s is None:
                raise SessionError("no study is running (start one with `teleview qoe run`)")
            if ctl.type == "study" and ctl.body["action"] == "start":
                s.start_attempt(self.task)
            elif ctl.type == "study":
                s.finish_attempt(self.task)
            else:
                s.answer(ctl.body["kind"], ctl.body["values"])
        except SessionError as exc:
            await self._reject(client, "study", str(exc))
            return
        self._study_step()

    def _parse(self, text: str):
        return parse_task_control(text)

    async def _reject(self, client, reason: str, message: str) -> None:
        self.last_error = message
        await super()._reject(client, reason, message)

    def _controller_changed(self) -> None:
        """A new page (or none) is in control: the vehicle stops and the next page's sequence numbers start over."""
        self.task.new_controller()

    async def _control(self, client, ctl) -> None:
        self.control_accepted[ctl.type] += 1
        if ctl.type == "drive":
            self.task.drive(ctl.body["seq"], ctl.body["throttle"], ctl.body["steer"])
        elif ctl.type == "viewpoint":
            try:
                self.task.set_viewpoint(ctl.body["name"])
            except ValueError as exc:  # a live rig has its one pair
                await self._reject(client, "viewpoint", str(exc))
                return
            await client.ws.send_str(json.dumps({"type": "ack", "viewpoint": ctl.body["name"]}))
        elif ctl.type == "augmentation":
            self.task.set_augmentation(ctl.body["name"])
            await client.ws.send_str(json.dumps({"type": "ack", "augmentation": ctl.body["name"]}))
        elif ctl.type == "ping":
            await client.ws.send_str(
                json.dumps({"type": "pong", "client_ms": ctl.body["client_ms"], "server_ns": time.time_ns()})
            )
        elif ctl.type in ("study", "answers"):
            await self._study(client, ctl)
        elif ctl.type == "presented":
            self.task.presented(ctl.body["frame_id"])
        elif ctl.type == "report":
            self.page_report = ctl.body

    def _publish(self, stream: str, chunk, tier: int = 0) -> None:
        if self.session is not None and self.session.attempt_over(self.task):
            self.session.finish_attempt(
                self.task
            )  # every target reached, or the time limit: rows written now
            self._study_step()
        if stream == "stereo" and tier == 0:
            state = self.task.frame_state(chunk.capture_ns - (self.engine.offset_ns or 0))
            if state is not None:
                # t_ns: the capture time on the server's wall clock (a live rig's frames carry its own clock)
                wall = {"t_ns": chunk.capture_ns} if "t_ns" not in state else {}
                text = json.dumps({"type": "frame", "capture_us": chunk.capture_ns // 1000, **state, **wall})
                for client in list(self.clients):
                    if not client.queue.full():
                        client.queue.put_nowait(text)
        super()._publish(stream, chunk, tier)

    def snapshot(self) -> dict:
        snap = super().snapshot()
        run = self.task.run
        rep = self.page_report
        src = self.engine.source
        page = {k: round(statistics.median(v), 2) for k, v in rep.items() if v}
        render_ms = round(statistics.median(src.render_ms), 2) if getattr(src, "render_ms", None) else None
        if getattr(self.task, "live", False):
            snap["task"] = {
                **self.task.snapshot(),
                "reached": 0,
                "targets": 0,
                "control_accepted": dict(self.control_accepted),
                "last_error": self.last_error,
                "page": page,
                "render_ms": render_ms,
                "unpaired_frames": getattr(src, "unpaired", 0),
            }
            return snap
        snap["task"] = {
            "viewpoint": self.task.viewpoint,
            "augmentation": self.task.augmentation,
            "reached": run.metrics.targets_reached,
            "targets": len(self.task.targets),
            "deadman_trips": self.task.deadman.trips,
            "stale_commands": self.task.stale_commands,
            "control_accepted": dict(self.control_accepted),
            "last_error": self.last_error,
            "page": {k: round(statistics.median(v), 2) for k, v in rep.items() if v},
            "render_ms": round(statistics.median(src.render_ms), 2)
            if getattr(src, "render_ms", None)
            else None,
        }
        return snap


def make_immersive(
    seed: int = 0,
    source: Source | None = None,
    pair: tuple[str, str] | None = None,
    source_name: str = "live",
    width: int = 480,
    height: int = 270,
    rate_hz: float = 20.0,
    host: str = "127.0.0.1",
    port: int = 8090,
    token: str | None = None,
    bitrate_kbit_s: int = 2500,
    targets: int = 5,
    wake_on_input: bool = True,
    session=None,
    allow_hosts: tuple[str, ...] = (),
) -> ImmersiveServer:
    """The task, its source, a console engine encoding the two eyes, and the server (not started).

    With ``source`` (any :class:`~teleview.sensors.Source` whose rig has a stereo pair; ``pair`` = (left, right)
    camera names, else :func:`~teleview.immersive.live.stereo_pair` picks it) the eyes are that rig's pair at its
    own size and rate, and the AR stands on its live depth; the task's options (seed, size, rate, targets) do not
    apply. Raises StereoPairError when the rig has no such pair (the source is closed then)."""
    if source is not None:
        if session is not None:
            raise ValueError("a study session runs on the remote task, not on a live source")
        try:
            left, right = stereo_pair(source.rig, pair)
        except StereoPairError:
            source.close()
            raise
        task = LiveStereo(source.rig, left, right, source_name)
        stereo = StereoPairSource(source, task)
        engine = ConsoleEngine(
            stereo, _NoViews(), on_chunk=None, view_rate_hz=0, bitrate_kbit_s=bitrate_kbit_s
        )
        return ImmersiveServer(engine, task, host, port, token, None, allow_hosts)
    task = RemoteTask(seed=seed, width=width, height=height, targets=targets)
    source = TaskSource(task, rate_hz=rate_hz, wake_on_input=wake_on_input)
    engine = ConsoleEngine(source, _NoViews(), on_chunk=None, view_rate_hz=0, bitrate_kbit_s=bitrate_kbit_s)
    return ImmersiveServer(engine, task, host, port, token, session, allow_hosts)


def serve_immersive(server: ImmersiveServer, duration_s: float = 0.0, on_url=print) -> dict:
    """Run ``server`` until Ctrl-C (or ``duration_s``); returns the final stats."""
    from .run import run_server

    return run_server(server, duration_s=duration_s, on_url=on_url)


class PlanMismatch(UserError, ValueError):
    """A plan that does not fit its study (or the remote task); the text lists every reason."""


def check_plan(study, plan, participant: str | None = None, source: str = "plan") -> list[str]:
    """Every reason ``plan`` (a DataFrame from ``teleview qoe plan``) does not match ``study``: missing columns,
    factor columns the study lacks, levels outside the study's, unknown phases, repeated trials, a participant not
    in the plan. Empty when it matches."""
    reasons = []
    need = ["participant", "trial", "phase", *study.factor_names]
    missing = [c for c in need if c not in plan.columns]
    if missing:
        reasons.append(
            f"{source}: columns {missing} missing (the study's factors are {list(study.factor_names)})"
        )
    known = {"participant", "trial", "phase", "block", "repetition", *study.factor_names}
    extra = [c for c in plan.columns if c not in known]
    if extra:
        reasons.append(f"{source}: columns {extra} are not factors of the study {study.name!r}")
    if missing:
        return reasons
    for f in study.factors:
        bad = plan[~plan[f.name].astype(str).isin(f.levels)]
        for i, v in zip(bad.index[:5], bad[f.name][:5], strict=False):
            reasons.append(
                f"{source}: row {i + 1}, column {f.name!r}: level {v!r} is not one of {list(f.levels)}"
            )
    bad_phase = plan[~plan["phase"].isin(["training", "test"])]
    for i, v in zip(bad_phase.index[:5], bad_phase["phase"][:5], strict=False):
        reasons.append(f"{source}: row {i + 1}, column 'phase': {v!r} is not 'training' or 'test'")
    dup = plan[plan.duplicated(["participant", "trial"], keep="first")]
    for i in dup.index[:5]:
        reasons.append(
            f"{source}: row {i + 1}: trial {plan.at[i, 'trial']} of {plan.at[i, 'participant']} repeats"
        )
    if participant is not None and participant not in set(plan["participant"].astype(str)):
        reasons.append(f"{source}: participant {participant!r} is not in the plan")
    return reasons


def load_study_session(study_path, plan_path, participant: str, out_path, attempt_limit_s: float = 120.0):
    """A :class:`~teleview.immersive.session.StudySession` for one participant of ``plan_path`` (made by
    ``teleview qoe plan`` from ``study_path``), appending to ``out_path``. Raises PlanMismatch with every reason
    when the plan does not fit the study or the remote task."""
    import pandas as pd

    from teleview.immersive.session import (
        IMPLICIT_MEASURES,
        TASK_FACTORS,
        CsvRowSink,
        Question,
        SessionError,
        StudySession,
        Trial,
    )
    from teleview.qoe.plan import load_study
    from teleview.qoe.questionnaires import SSQ_ITEMS, SSQ_LEVELS, SSQ_MEASURE_PREFIX

    study = load_study(study_path)
    plan_path = Path(plan_path)
    if not plan_path.is_file():
        raise PlanMismatch(f"{plan_path}: plan file not found")
    plan = pd.read_csv(plan_path, dtype={"participant": str})
    reasons = check_plan(study, plan, participant, str(plan_path))
    lacking = [f for f in TASK_FACTORS if f not in study.factor_names]
    if lacking:
        reasons.append(
            f"{study.source}: the remote task needs the factors {list(TASK_FACTORS)}; lacks {lacking}"
        )
    if reasons:
        raise PlanMismatch("the plan does not match the study:\n  - " + "\n  - ".join(reasons))
    rows = plan[plan["participant"].astype(str) == participant].sort_values("trial")
    trials = [
        Trial(participant, int(r["trial"]), str(r["phase"]), {f: str(r[f]) for f in study.factor_names})
        for _, r in rows.iterrows()
    ]
    ratings = [
        Question(m.name, m.question or m.name, m.scale.low, m.scale.high, tuple(m.scale.anchors))
        for m in study.measures
        if m.kind == "rating" and m.scale is not None
    ]
    ssq = [Question(i.key, i.label, 0, 3, SSQ_LEVELS) for i in SSQ_ITEMS]
    task_measures = tuple(m.name for m in study.measures if m.kind == "task" and m.name in IMPLICIT_MEASURES)
    try:
        return StudySession(
            trials,
            study.factor_names,
            ratings,
            ssq,
            tuple(study.ssq_phases),
            CsvRowSink(out_path, study.factor_names),
            measures=task_measures,
            attempt_limit_s=attempt_limit_s,
            ssq_prefix=SSQ_MEASURE_PREFIX,
        )
    except SessionError as exc:
        raise PlanMismatch(str(exc)) from None
