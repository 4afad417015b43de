"""A simulated mine drift with a rig (two cameras, a spinning lidar, a boom) and exact ground truth.

    from teleview.sim import SimConfig, MineDrift, SimSource
    drift = MineDrift(SimConfig(seed=0))
    gt = drift.ground_truth("cam_a", t_ns=0)      # image, depth, occluder mask, views without the boom
    scan = drift.lidar_scan(0)                    # noisy rolling scan; lidar_truth(0) is exact

See docs/sim.md.
"""

from .config import (
    BoomConfig,
    CameraConfig,
    DriveConfig,
    LidarConfig,
    LightConfig,
    MoverConfig,
    SimConfig,
    SimConfigError,
    TunnelConfig,
)
from .drift import GroundTruth, MineDrift
from .source import SimSource

__all__ = [
    "SimConfig",
    "SimConfigError",
    "CameraConfig",
    "DriveConfig",
    "LidarConfig",
    "TunnelConfig",
    "BoomConfig",
    "MoverConfig",
    "LightConfig",
    "MineDrift",
    "GroundTruth",
    "SimSource",
]
