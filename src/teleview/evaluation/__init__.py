"""The measurements behind ``teleview eval`` and the benchmarks: each stage against its oracle (ground truth of the
simulator, real KITTI frames, published data), as functions that return plain dicts. It stands on top of the
stages it measures, so no stage ever imports the simulator.

- :mod:`teleview.evaluation.depth`: depth completion on KITTI object and raw frames against held-out lidar points;
- :mod:`teleview.evaluation.views`: completion, the temporal filter, occluder removal, novel views and the
  pipeline's speed;
- :mod:`teleview.evaluation.motion`: scans deskewed and reprojected on the moving simulator.
"""
