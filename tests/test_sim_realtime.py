"""A real-time SimSource behaves like a live sensor: a slow consumer makes it skip samples, not fall behind."""

import time

from teleview.sim import SimConfig, SimSource


def test_realtime_sim_skips_instead_of_lagging():
    cfg = SimConfig(seed=0).with_camera_size(160, 90).with_lidar(columns=128)
    src = SimSource(cfg, duration_s=1.0, realtime=True)
    t0 = time.monotonic()
    lags = []
    for n, sample in enumerate(src, 1):
        lags.append((time.monotonic() - t0) - (sample.capture_ns - src._t0_ns) * 1e-9)
        if n == 3:
            time.sleep(0.5)  # the consumer stalls for 12 camera periods
    # after the stall the next samples are current again: the lag stays below a couple of frame periods
    assert max(lags[4:]) < 0.5, lags
    assert src.skipped["cam_a"] >= 8  # 0.5 s at 25 fps is 12 frames; most of them skipped
    assert src.delivered["cam_a"] + src.skipped["cam_a"] == 25  # 1 s of frames, each delivered or skipped


def test_a_sim_slower_than_real_time_skips_every_camera_alike():
    """Each camera frame takes 50 ms to make (more than the 40 ms period): the cameras of one instant are judged
    together, so both lose the same frames. Before, the camera rendered first always looked current and the
    second was always behind: cam_b got no frame at all (counted by hand: delivered per camera)."""
    cfg = SimConfig(seed=0).with_camera_size(160, 90).with_lidar(columns=128)
    src = SimSource(cfg, duration_s=1.2, realtime=True)
    render = src.drift.camera_frame

    def slow(name, seq):
        time.sleep(0.05)
        return render(name, seq)

    src.drift.camera_frame = slow
    list(src)
    a, b = src.delivered["cam_a"], src.delivered["cam_b"]
    assert a >= 5 and abs(a - b) <= 1, src.delivered
    assert src.delivered["cam_a"] + src.skipped["cam_a"] == 30
