"""The live remote task: the vehicle driven by validated commands (with a dead-man stop), its targets and metrics,
and a :class:`~teleview.sensors.Source` that renders the active viewpoint's stereo pair at a fixed rate.

Per rendered frame, :meth:`RemoteTask.frame_state` gives what the page draws over it: the vehicle pose, the last
applied command, the A1 anchors of the active target for each eye (stereo-correct, see
:func:`teleview.immersive.stereo_anchor`), the A2 grid cells and the A3 offsets. Capture times are wall-clock
nanoseconds (``time.time_ns``), so the console's latency arithmetic applies unchanged.
"""

from __future__ import annotations

import collections
import threading
import time

import numpy as np

from teleview.rig import CameraSpec, Rig
from teleview.sensors import Frame, Sample, Source

from .ar import grid_map, stereo_anchor, xyz_distance
from .control import AUGMENTATIONS, VIEWPOINTS, DeadMan
from .scene_stereo import DEFAULT_BASELINE_M, TARGET_HEIGHT_M, TaskScene, task_viewpoints
from .sphere import ProjectionSphere
from .task import Arena, TaskRun, VehicleParams, VehicleState, place_targets, step_vehicle

__all__ = [
    "RemoteTask",
    "TaskSource",
    "sphere_mesh",
    "viewpoint_hello",
    "ANCHOR_ABOVE_TARGET_M",
    "SPHERE_RADIUS_M",
]

#: the A1 indicator floats this far above the top of the active target's post
ANCHOR_ABOVE_TARGET_M = 0.12
SPHERE_RADIUS_M = 10.0
#: rendered frames allowed on their way to a page that acknowledges what it presents
MAX_IN_FLIGHT = 2
GRID_CELL_M = 0.25
GRID_HALF_CELLS = 8


def sphere_mesh(sphere: ProjectionSphere, cols: int = 24, rows: int = 14) -> dict:
    """The part of ``sphere`` its image covers, as a triangle grid in the sphere's own axes (x right, y down,
    z forward): vertex positions (m), texture coordinates (u right, v up, as WebGL samples an image uploaded with
    flipY) and triangle indices; JSON-ready lists."""
    cam = sphere.camera
    u = np.linspace(-0.5, cam.width - 0.5, cols + 1)
    v = np.linspace(-0.5, cam.height - 0.5, rows + 1)
    uu, vv = np.meshgrid(u, v)
    pix = np.column_stack([uu.ravel(), vv.ravel()])
    local = ProjectionSphere(cam, sphere.radius_m, np.eye(4)).pixel_to_sphere(pix)
    uvs = np.column_stack([(pix[:, 0] + 0.5) / cam.width, 1.0 - (pix[:, 1] + 0.5) / cam.height])
    idx = []
    for r in range(rows):
        for c in range(cols):
            a = r * (cols + 1) + c
            b, d = a + 1, a + cols + 1
            idx += [a, d, b, b, d, d + 1]
    return {
        "positions": np.round(local, 5).ravel().tolist(),
        "uvs": np.round(uvs, 6).ravel().tolist(),
        "indices": idx,
    }


def viewpoint_hello(vp) -> dict:
    """What the page needs once per viewpoint: per eye the sphere's pose and mesh; the pair's size, baseline and
    the angles the image spans (for the preview to fit the whole image in each eye's view)."""
    eyes = {}
    for eye, cam in (("left", vp.left), ("right", vp.right)):
        sph = ProjectionSphere(cam, SPHERE_RADIUS_M, cam.world_from_camera)
        eyes[eye] = {
            "world_from_sphere": np.round(sph.world_from_sphere, 7).ravel().tolist(),
            "mesh": sphere_mesh(sph),
        }
    cam = vp.left
    # the image's outer edge (pixel centres at 0 .. W-1, so its edge at -0.5 and W-0.5), undistorted
    s = np.linspace(0.0, 1.0, 65)
    w, h = cam.width - 0.5, cam.height - 0.5
    border = np.concatenate(
        [
            np.column_stack([-0.5 + s * (w + 0.5), np.full_like(s, -0.5)]),
            np.column_stack([-0.5 + s * (w + 0.5), np.full_like(s, h)]),
            np.column_stack([np.full_like(s, -0.5), -0.5 + s * (h + 0.5)]),
            np.column_stack([np.full_like(s, w), -0.5 + s * (h + 0.5)]),
        ]
    )
    xy = cam.undistort_normalised(cam.normalised_from_pixels(border))
    vfov = 2 * np.degrees(np.arctan((vp.left.height / 2) / vp.left.fy))
    return {
        **eyes,
        "baseline_m": vp.baseline_m,
        "width": vp.left.width,
        "height": vp.left.height,
        "vfov_deg": float(vfov),
        # the image's full extent about the sphere centre (distortion and principal point included)
        "hfov_deg": float(2 * np.degrees(np.arctan(np.abs(xy[:, 0]).max()))),
        "vfov_image_deg": float(2 * np.degrees(np.arctan(np.abs(xy[:, 1]).max()))),
    }


class RemoteTask:
    """Vehicle, targets, viewpoints and metrics of one attempt; thread-safe (commands arrive on the server's loop,
    ticks on the source's thread)."""

    def __init__(
        self,
        seed: int = 0,
        targets: int = 5,
        arena: Arena | None = None,
        params: VehicleParams | None = None,
        width: int = 480,
        height: int = 270,
        baseline_m: float = DEFAULT_BASELINE_M,
        deadman_timeout_s: float = 0.5,
        clock=time.monotonic,
    ):
        self.arena = arena or Arena()
        self.params = params or VehicleParams()
        self.rng = np.random.default_rng(seed)
        self.targets = place_targets(self.rng, targets, self.arena)
        self.viewpoints = task_viewpoints(self.arena, width, height, baseline_m)
        self.scene = TaskScene(self.arena, self.targets, self.params)
        self.clock = clock
        self.deadman = DeadMan(deadman_timeout_s)
        self.viewpoint = VIEWPOINTS[0]
        self.augmentation = "A1"
        self.state = VehicleState()
        self.stale_commands = 0
        self._lock = threading.Lock()
        #: set when a command changes, so the source renders at once (input to visible motion stays short)
        self.wake = threading.Event()
        #: flow control: frames rendered and frames the page reported presented (None until a page acks)
        self.frame_id = 0
        self.presented_id: int | None = None
        self._acked = threading.Condition()
        self._command = (0.0, 0.0)
        self._command_seq = -1
        self._applied_seq = -1
        self._last_tick_s: float | None = None
        self._states: collections.OrderedDict[int, dict] = collections.OrderedDict()
        self.new_attempt()

    # -- commands (any thread) ----------------------------------------------------------------------------------
    def new_attempt(self, start_ns: int | None = None) -> TaskRun:
        """Reset the vehicle to the start and the targets to a fresh random order."""
        with self._lock:
            self.state = VehicleState()
            self.run = TaskRun(
                self.targets, self.params, self.rng, start_ns=time.time_ns() if start_ns is None else start_ns
            )
            return self.run

    def drive(self, seq: int, throttle: float, steer: float) -> bool:
        """Hold a validated command; an older ``seq`` than the held one is ignored (counted) and returns False."""
        with self._lock:
            if seq < self._command_seq:
                self.stale_commands += 1
                return False
            self._command_seq = seq
            changed = (throttle, steer) != self._command
            self._command = (throttle, steer)
            self.deadman.feed(self.clock())
        if changed:
            self.wake.set()  # a new input: render the next frame now, not at the next tick
        return True

    def new_controller(self) -> None:
        """Control changed hands: drop the held command (the vehicle stops) and accept any sequence number again,
        so a reloaded page, starting at 1, drives at once."""
        with self._lock:
            self._command_seq = -1
            self._command = (0.0, 0.0)
        self.wake.set()

    def presented(self, frame_id: int) -> None:
        """The page drew frame ``frame_id``: the source may render the next one (see :meth:`wait_for_page`)."""
        with self._acked:
            if self.presented_id is None or frame_id > self.presented_id:
                self.presented_id = min(frame_id, self.frame_id)
            self._acked.notify_all()

    def wait_for_page(self, max_in_flight: int, timeout_s: float) -> bool:
        """Block while more than ``max_in_flight`` rendered frames are not yet presented (only once a page has
        acknowledged frames at all), so a slow page gets fewer, fresher frames instead of a growing queue.
        Returns False on timeout."""
        with self._acked:
            return self._acked.wait_for(
                lambda: self.presented_id is None or self.frame_id - self.presented_id < max_in_flight,
                timeout_s,
            )

    def set_viewpoint(self, name: str) -> None:
        if name not in self.viewpoints:
            raise ValueError(f"viewpoint must be one of {list(self.viewpoints)}, got {name!r}")
        self.viewpoint = name

    def set_augmentation(self, name: str) -> None:
        if name not in AUGMENTATIONS:
            raise ValueError(f"augmentation must be one of {list(AUGMENTATIONS)}, got {name!r}")
        self.augmentation = name

    # -- simulation (the source's thread) -----------------------------------------------------------------------
    def tick(self, t_ns: int) -> dict:
        """Advance the vehicle to now under the held command (zero when the dead-man has tripped); return this
        instant's frame state."""
        with self._lock:
            now = self.clock()
            dt = 0.0 if self._last_tick_s is None else min(0.2, max(0.0, now - self._last_tick_s))
            self._last_tick_s = now
            throttle, steer = self._command if self.deadman.alive(now) else (0.0, 0.0)
            if (throttle, steer) == (0.0, 0.0):
                self._command = (0.0, 0.0)
            self._applied_seq = self._command_seq
            self.state = self.arena.contain(step_vehicle(self.state, self.params, throttle, steer, dt))
            touch = self.run.update(t_ns, self.state)
            self.frame_id += 1
            st = self._frame_state(t_ns, touch)
            self._states[t_ns] = st
            while len(self._states) > 64:
                self._states.popitem(last=False)
            return st

    def frame_state(self, t_ns: int) -> dict | None:
        """The state recorded with the frame captured at ``t_ns`` (None when unknown or too old)."""
        with self._lock:
            return self._states.get(t_ns)

    def _frame_state(self, t_ns: int, touch) -> dict:
        vp = self.viewpoints[self.viewpoint]
        s = self.state
        out = {
            "t_ns": t_ns,
            "frame_id": self.frame_id,
            "viewpoint": self.viewpoint,
            "augmentation": self.augmentation,
            "applied_seq": self._applied_seq,
            "vehicle": {"x_m": s.x_m, "y_m": s.y_m, "heading_rad": s.heading_rad, "speed_m_s": s.speed_m_s},
            "active": self.run.active,
            "reached": self.run.metrics.targets_reached,
            "touched": None if touch is None else touch.target,
            "deadman_trips": self.deadman.trips,
        }
        active = self.run.active
        out["anchors"] = None
        out["xyz_m"] = None
        if active is not None:
            point = self.targets[active] + [0.0, 0.0, TARGET_HEIGHT_M + ANCHOR_ABOVE_TARGET_M]
            out["anchors"] = self.anchors(vp, point)
            out["xyz_m"] = np.round(xyz_distance(s.vehicle_from_world, self.targets[active]), 4).tolist()
            out["target_in_world"] = point.tolist()
        cells = grid_map(s.vehicle_from_world, self.targets, GRID_CELL_M, GRID_HALF_CELLS)
        out["grid"] = {"cells": cells.tolist(), "half_cells": GRID_HALF_CELLS, "cell_m": GRID_CELL_M}
        return out

    @staticmethod
    def anchors(vp, point_in_world) -> dict | None:
        """Each eye's A1 anchor for a world point, from its pixels in the two cameras, as offsets from that eye's
        sphere centre in the sphere's axes (so the page can keep them on the eye's sphere as the head moves)."""
        pl, zl = vp.left.project(np.asarray(point_in_world)[None])
        pr, zr = vp.right.project(np.asarray(point_in_world)[None])
        if not (zl[0] > 0 and zr[0] > 0 and vp.left.in_image(pl)[0] and vp.right.in_image(pr)[0]):
            return None  # not seen by both eyes: no stereo anchor
        sl = ProjectionSphere(vp.left, SPHERE_RADIUS_M, vp.left.world_from_camera)
        sr = ProjectionSphere(vp.right, SPHERE_RADIUS_M, vp.right.world_from_camera)
        try:
            a = stereo_anchor(sl, sr, pl, pr)
        except ValueError:
            return None
        out = {}
        for eye, sph, anchor, px in (
            ("left", sl, a.left_in_world, pl[0]),
            ("right", sr, a.right_in_world, pr[0]),
        ):
            r = sph.world_from_sphere[:3, :3]
            out[eye] = {
                "offset_in_sphere_m": np.round(r.T @ (anchor - sph.centre_in_world), 5).tolist(),
                "pixel": np.round(px, 3).tolist(),
            }
        return out

    def hello(self) -> dict:
        """What the page needs once: per viewpoint and eye, the sphere mesh and pose; the task's constants."""
        vps = {name: viewpoint_hello(vp) for name, vp in self.viewpoints.items()}
        return {
            "viewpoints": vps,
            "augmentations": list(AUGMENTATIONS),
            "viewpoint": self.viewpoint,
            "augmentation": self.augmentation,
            "sphere_radius_m": SPHERE_RADIUS_M,
            "targets": len(self.targets),
            "deadman_timeout_s": self.deadman.timeout_s,
        }

    def render(self, eye: str) -> np.ndarray:
        vp = self.viewpoints[self.viewpoint]
        cam = vp.left if eye == "left" else vp.right
        reached = [e.target for e in self.run.metrics.touches]
        return self.scene.render(cam, self.state, self.run.active, reached)[0]


class TaskSource(Source):
    """The active viewpoint's stereo pair at ``rate_hz`` as one side-by-side frame, camera ``stereo``: the left
    eye's image in columns [0, W), the right eye's in [W, 2W), captured at the same instant (one encoder and one
    decoder for both eyes, and the pair can never tear apart)."""

    def __init__(self, task: RemoteTask, rate_hz: float = 20.0, wake_on_input: bool = True):
        if not rate_hz > 0:
            raise ValueError(f"rate_hz must be positive, got {rate_hz}")
        self.task = task
        self.rate_hz = rate_hz
        #: render at once when a command changes (False: only on the fixed ticks, the benchmark's baseline)
        self.wake_on_input = wake_on_input
        cam = task.viewpoints[task.viewpoint].left
        k = np.array(cam.K)
        stereo = cam.__class__("stereo", 2 * cam.width, cam.height, k, cam.dist)
        self.rig = Rig("remote_task", {"stereo": CameraSpec(stereo, rate_hz)})
        self.finished = False
        #: wall time of the last frames' tick + render of both eyes (ms)
        self.render_ms: collections.deque[float] = collections.deque(maxlen=100)
        self._seq = 0
        self._next_s: float | None = None
        self._closed = False
        task.render("left")  # compile and warm the ray caster before the first timed frame

    def read(self, timeout_s: float | None = None) -> Sample | None:
        if self._closed:
            self.finished = True
            return None
        now = time.monotonic()
        if self._next_s is None:
            self._next_s = now
        wait = self._next_s - now
        woken = self.wake_on_input and self.task.wake.is_set()
        if wait > 0 and not woken:
            step = wait if timeout_s is None else min(wait, timeout_s)
            woken = self.task.wake.wait(step) if self.wake_on_input else bool(time.sleep(step))
            if not woken and timeout_s is not None and wait > timeout_s:
                return None
        if not woken:
            # at most MAX_IN_FLIGHT frames between render and the page's screen (bounded, not growing, latency);
            # a frame answering a new input goes at once, one over the bound
            self.task.wait_for_page(MAX_IN_FLIGHT, 0.5)
        self.task.wake.clear()
        # the next frame one period after this one; a slow render skips ticks instead of falling behind
        self._next_s = time.monotonic() + 1.0 / self.rate_hz
        t_ns = time.time_ns()
        t0 = time.perf_counter()
        self.task.tick(t_ns)
        image = np.concatenate([self.task.render("left"), self.task.render("right")], axis=1)
        self.render_ms.append((time.perf_counter() - t0) * 1e3)
        self._seq += 1
        return Frame(image, "stereo", t_ns, self._seq)

    def close(self) -> None:
        self._closed = True
