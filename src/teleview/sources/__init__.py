"""Open any source from a spec string: the one place the CLI and the demo turn words into a Source.

Accepted forms (see :data:`SPEC_FORMS`)::

    sim                              the simulated mine drift, endless
    sim:seed=3,duration=5,width=640,height=360,fps=25,columns=512,lidar=off,boom=off,realtime=true
    kitti:PATH                       a KITTI object root (calib/, image_2/, velodyne/) or a raw drive folder
    kitti:DRIVE,calib=DIR            a KITTI raw drive with its calibration folder given explicitly
    rec.mcap   or   mcap:PATH        a teleview MCAP recording (the rig comes from the file)
    ros2:PATH  or   bag.db3          a ROS 2 bag: its folder, or one .db3 or .mcap file (the rig from camera_info
                                     and /tf_static)
    gst:<pipeline description>       a live GStreamer camera, e.g. gst:videotestsrc pattern=ball
    display:TOPOLOGY[,node=NAME]     what a transport display node receives (the topology's display node, or
                                     NAME): the cameras' frames, the lidar scans, the rig from the camera nodes

A rig override (``rig=``, ``--rig rig.toml``) applies to ``mcap`` and ``ros2`` (replaces the rig stored in or built
from the file), ``gst`` (the camera's calibration) and ``display`` (instead of the rig the camera nodes send); the
simulator and KITTI define their own rigs.
"""

from __future__ import annotations

import dataclasses
import math
import time
from pathlib import Path

from teleview.errors import UserError
from teleview.fields import hint
from teleview.rig import Rig
from teleview.sensors import Source

__all__ = ["open_source", "SourceSpecError", "SPEC_FORMS", "parse_sim_options"]

SPEC_FORMS = (
    "sim[:key=value,...]  (keys: seed, duration, realtime, width, height, fps, cameras, lidar, beams, columns, "
    "lidar_hz, boom)",
    "kitti:PATH  (a KITTI object root with calib/ image_2/ velodyne/, or a raw drive folder; raw: ,calib=DIR)",
    "PATH.mcap  or  mcap:PATH  (a teleview MCAP recording)",
    "ros2:PATH  or  PATH.db3  (a ROS 2 bag: its folder, or one .db3 or .mcap file)",
    "gst:<GStreamer source description>  (e.g. gst:videotestsrc pattern=ball, gst:v4l2src device=/dev/video0)",
    "display:TOPOLOGY.toml[,node=NAME]  (what a transport display node receives; start the camera nodes with "
    "teleview stream up)",
)

#: how long a display source waits for the camera nodes to send the rig
DISPLAY_RIG_WAIT_S = 15.0

_SIM_KEYS = {
    "seed": "int, the scene's random seed",
    "duration": "seconds of rig time, then the source ends (default: endless)",
    "realtime": "true/false, pace delivery to the wall clock",
    "width": "pixels, every camera (with height)",
    "height": "pixels, every camera (with width)",
    "fps": "camera frame rate in Hz",
    "cameras": "the cameras to keep, joined by '+', e.g. cam_a",
    "lidar": "off to drop the lidar",
    "beams": "lidar beams",
    "columns": "lidar columns per sweep",
    "lidar_hz": "lidar sweep rate in Hz",
    "boom": "off to remove the occluding boom",
    "speed": "m/s, the machine drives along the drift (0 to 5; its exact poses are the source's pose stream; "
    "the source ends where it would reach the drift's end or a wall)",
    "turn": "deg/s, the machine turns while it drives (with speed)",
}


class SourceSpecError(UserError, ValueError):
    """A source spec string is not one of the accepted forms, or names something that does not exist."""


def _accepted() -> str:
    return "accepted forms:\n  " + "\n  ".join(SPEC_FORMS)


def _bool(key: str, text: str) -> bool:
    low = text.strip().lower()
    if low in ("1", "true", "yes", "on"):
        return True
    if low in ("0", "false", "no", "off"):
        return False
    raise SourceSpecError(f"sim option {key}={text!r}: expected true/false (or on/off)")


def _number(key: str, text: str, kind):
    try:
        value = kind(text)
    except ValueError:
        raise SourceSpecError(
            f"sim option {key}={text!r}: expected {'an integer' if kind is int else 'a number'}"
        ) from None
    if not math.isfinite(value):
        raise SourceSpecError(f"sim option {key}={text!r}: expected a finite number")
    return value


def parse_sim_options(text: str) -> dict[str, str]:
    """``"seed=3,duration=5"`` to ``{"seed": "3", "duration": "5"}``; unknown keys are an error listing the keys."""
    out: dict[str, str] = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        if "=" not in part:
            raise SourceSpecError(f"sim option {part!r}: expected key=value; keys: {', '.join(_SIM_KEYS)}")
        key, value = (s.strip() for s in part.split("=", 1))
        if key not in _SIM_KEYS:
            keys = "\n  ".join(f"{k}: {v}" for k, v in _SIM_KEYS.items())
            raise SourceSpecError(
                f"unknown sim option {key!r} ({hint(key, _SIM_KEYS)}); the sim options are:\n  {keys}"
            )
        out[key] = value
    return out


def _open_sim(options: str, realtime: bool | None) -> Source:
    from teleview.sim.config import SimConfigError

    try:
        return _build_sim(options, realtime)
    except SimConfigError as exc:
        raise SourceSpecError(f"sim:{options}: {exc}") from None


def _build_sim(options: str, realtime: bool | None) -> Source:
    from teleview.sim import SimConfig, SimSource

    opts = parse_sim_options(options)
    cfg = SimConfig(seed=_number("seed", opts["seed"], int)) if "seed" in opts else SimConfig()
    if "cameras" in opts:
        keep = [c for c in opts["cameras"].split("+") if c]
        have = [c.name for c in cfg.cameras]
        missing = [c for c in keep if c not in have]
        if missing:
            raise SourceSpecError(
                f"sim option cameras={opts['cameras']!r}: no camera {missing}; the sim has {have}"
            )
        cfg = dataclasses.replace(cfg, cameras=tuple(c for c in cfg.cameras if c.name in keep))
    if ("width" in opts) != ("height" in opts):
        raise SourceSpecError("sim options width and height go together (e.g. width=640,height=360)")
    if "width" in opts:
        cfg = cfg.with_camera_size(
            _number("width", opts["width"], int), _number("height", opts["height"], int)
        )
    if "fps" in opts:
        fps = _number("fps", opts["fps"], float)
        cfg = dataclasses.replace(
            cfg, cameras=tuple(dataclasses.replace(c, rate_hz=fps) for c in cfg.cameras)
        )
    if "lidar" in opts and not _bool("lidar", opts["lidar"]):
        cfg = dataclasses.replace(cfg, lidar=None)
    lidar_changes = {}
    for key, field_name, kind in (
        ("beams", "beams", int),
        ("columns", "columns", int),
        ("lidar_hz", "rate_hz", float),
    ):
        if key in opts:
            lidar_changes[field_name] = _number(key, opts[key], kind)
    if lidar_changes:
        if cfg.lidar is None:
            raise SourceSpecError("sim options beams/columns/lidar_hz need the lidar (drop lidar=off)")
        cfg = cfg.with_lidar(**lidar_changes)
    if "boom" in opts and not _bool("boom", opts["boom"]):
        cfg = dataclasses.replace(cfg, boom=None)
    if "turn" in opts and "speed" not in opts:
        raise SourceSpecError("sim option turn needs speed (the machine turns while it drives), e.g. speed=3,turn=6")
    if "speed" in opts:
        from teleview.sim.config import DriveConfig

        speed = _number("speed", opts["speed"], float)
        turn = _number("turn", opts["turn"], float) if "turn" in opts else 0.0
        cfg = dataclasses.replace(cfg, drive=DriveConfig(segments=((0.0, speed, turn),)))
    duration = _number("duration", opts["duration"], float) if "duration" in opts else None
    if duration is not None and duration < 0:
        raise SourceSpecError(f"sim option duration={opts['duration']!r}: expected seconds >= 0")
    rt = _bool("realtime", opts["realtime"]) if "realtime" in opts else bool(realtime)
    return SimSource(cfg, duration_s=duration, realtime=rt)


def _open_kitti(text: str) -> Source:
    calib_dir = None
    path_text = text
    if "," in text and text.rsplit(",", 1)[1].strip().startswith("calib="):
        path_text, opt = text.rsplit(",", 1)
        calib_dir = Path(opt.split("=", 1)[1].strip()).expanduser()
    root = Path(path_text).expanduser()
    if not root.is_dir():
        raise SourceSpecError(
            f"kitti:{root}: no such folder (expected a KITTI object root or a raw drive folder)"
        )
    from teleview.sensors import kitti

    if (root / "calib").is_dir() and ((root / "image_2").is_dir() or (root / "velodyne").is_dir()):
        if calib_dir is not None:
            raise SourceSpecError(
                f"kitti:{root}: an object root carries its own calib/; calib= is for raw drives"
            )
        return kitti.KittiObjectSource(root)
    if (root / "image_02").is_dir() or (root / "velodyne_points").is_dir():
        calib = calib_dir if calib_dir is not None else root.parent
        if not (calib / "calib_cam_to_cam.txt").is_file():
            raise SourceSpecError(
                f"kitti:{root}: a raw drive, but {calib / 'calib_cam_to_cam.txt'} does not exist; "
                "give the calibration folder as kitti:DRIVE,calib=DIR"
            )
        return kitti.KittiRawSource(root, calib)
    raise SourceSpecError(
        f"kitti:{root}: neither a KITTI object root (calib/ with image_2/ or velodyne/) nor a raw drive folder "
        "(image_02/ or velodyne_points/)"
    )


def _open_display(text: str, rig: Rig | None) -> Source:
    path_text, _, opt = text.partition(",")
    node = None
    if opt.strip():
        key, _, value = opt.partition("=")
        if key.strip() != "node" or not value.strip():
            raise SourceSpecError(f"display:{text}: the one option is node=NAME, got {opt.strip()!r}")
        node = value.strip()
    path = Path(path_text.strip()).expanduser()
    if not path_text.strip():
        raise SourceSpecError(f"display: needs a topology file, e.g. display:site.toml; {_accepted()}")
    if not path.is_file():
        raise SourceSpecError(f"display:{path}: no such topology file")
    from teleview.transport.nodes import build_node
    from teleview.transport.topology import load_topology

    topo = load_topology(path)  # a TopologyError (a ValueError) names the file, line and field
    displays = [n for n, spec in topo.nodes.items() if spec.kind == "display"]
    if node is None:
        if len(displays) != 1:
            raise SourceSpecError(
                f"display:{path}: {len(displays)} display nodes ({', '.join(displays) or 'none'}); "
                "name one with ,node=NAME"
            )
        node = displays[0]
    elif node not in displays:
        raise SourceSpecError(f"display:{path}: no display node {node!r}; its display nodes: {displays}")
    src = build_node(topo, node, passthrough=True, connect_wait_s=DISPLAY_RIG_WAIT_S)
    if rig is not None:
        src.rig = rig
        return src
    if src.metadata is None:
        src.close()
        raise SourceSpecError(
            f"display:{path}: no camera node of it has a metadata_port, so none sends the rig (or the scans); "
            "give the rig with --rig"
        )
    deadline = time.monotonic() + DISPLAY_RIG_WAIT_S
    got = None
    while got is None and time.monotonic() < deadline:  # ask again: a camera node may still be starting
        got = src.fetch_rig(timeout_s=min(1.0, max(0.1, deadline - time.monotonic())))
    if got is None:
        src.close()
        raise SourceSpecError(
            f"display:{path}: node {node!r} got no rig from the camera nodes within {DISPLAY_RIG_WAIT_S:.0f} s "
            f"(start them first: teleview stream up {path}; or give the rig with --rig)"
        )
    return src


def open_source(
    spec: str,
    *,
    rig: Rig | str | Path | None = None,
    realtime: bool | None = None,
    camera: str | None = None,
) -> Source:
    """The Source a spec string names (module docstring). ``rig`` (a Rig or a rig file for ``load_rig``)
    overrides the rig where that makes sense; ``realtime`` paces sim and mcap sources to the wall clock; ``camera``
    names a gst camera (default: the rig's only camera, else ``camera``)."""
    if not isinstance(spec, str) or not spec.strip():
        raise SourceSpecError(f"empty source spec; {_accepted()}")
    spec = spec.strip()
    kind, _, rest = spec.partition(":")
    kind_l = kind.lower()
    if isinstance(rig, str | Path):
        from teleview.rig.load import load_rig

        rig = load_rig(rig)

    if kind_l == "sim":
        if rig is not None:
            raise SourceSpecError("--rig does not apply to sim: the simulator defines its own rig")
        return _open_sim(rest, realtime)
    if kind_l == "kitti":
        if rig is not None:
            raise SourceSpecError(
                "--rig does not apply to kitti: KITTI sources read the dataset's calibration"
            )
        if not rest:
            raise SourceSpecError(f"kitti: needs a folder, e.g. kitti:/data/kitti/object; {_accepted()}")
        return _open_kitti(rest)
    if kind_l == "gst":
        if not rest.strip():
            raise SourceSpecError(
                f"gst: needs a GStreamer source description, e.g. gst:videotestsrc; {_accepted()}"
            )
        from teleview.transport.gst_source import GstCameraSource

        if camera is None:
            camera = next(iter(rig.cameras)) if rig is not None and len(rig.cameras) == 1 else "camera"
        return GstCameraSource(rest.strip(), camera_name=camera, rig=rig)
    if kind_l == "display":
        return _open_display(rest, rig)
    if kind_l == "ros2" or spec.lower().endswith(".db3"):
        path = Path(rest if kind_l == "ros2" else spec).expanduser()
        if not str(path).strip() or str(path) == ".":
            raise SourceSpecError(
                f"ros2: needs a bag, e.g. ros2:/data/run1 (its folder) or ros2:run1.db3; {_accepted()}"
            )
        from teleview.sensors.ros2_bag import Ros2BagSource

        return Ros2BagSource(path, rig=rig, realtime=bool(realtime))
    if kind_l == "mcap" or spec.lower().endswith(".mcap"):
        path = Path(rest if kind_l == "mcap" else spec).expanduser()
        if not path.is_file():
            raise SourceSpecError(f"{path}: no such MCAP recording")
        from teleview.sensors.mcap_io import McapSource

        from .video import h264_decoder

        return McapSource(path, rig=rig, realtime=bool(realtime), video_decoder=h264_decoder)
    raise SourceSpecError(f"unknown source {spec!r}; {_accepted()}")
