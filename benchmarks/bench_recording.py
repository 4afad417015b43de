"""Size and quality of H.264 recordings against JPEG recordings of the same frames, side by side in one run.

For each frame set (the simulated rig's two 1280x720 cameras at 25 fps; the two KITTI object-benchmark frames in
../shared/data) it records the frames with ``image_format="jpeg"`` (quality 90, the default) and with
``image_format="h264"`` at several x264 quantizers, replays every file through teleview, and measures PSNR
(OpenCV's ``cv2.PSNR``) of each replayed frame against its source frame. The figure of merit is the size ratio
JPEG / H.264 at equal PSNR: the smallest H.264 file whose mean PSNR is within 1 dB of the JPEG file's.
Writes benchmarks/results/recording.json.

    .venv/bin/python benchmarks/bench_recording.py [--seconds 4] [--quantizers 16,18,...]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent))
from common import environment, write  # noqa: E402

DATA = Path(os.environ.get("TELEVIEW_DATA", Path(__file__).resolve().parents[2] / "shared" / "data"))


class _Replay:
    """A list of samples as a Source for ``record``."""

    def __init__(self, samples, rig):
        self.samples, self.rig, self.finished, self._i = samples, rig, False, 0

    def read(self, timeout_s=None):
        if self._i >= len(self.samples):
            self.finished = True
            return None
        self._i += 1
        return self.samples[self._i - 1]


def _measure(frames, rig, tmp: Path, label: str, **options) -> dict:
    from teleview.sensors.mcap_io import McapSource, record
    from teleview.sources.video import h264_decoder

    path = tmp / f"{label}.mcap"
    path.unlink(missing_ok=True)
    t0 = time.perf_counter()
    stats = record(_Replay(frames, rig), path, queue_depth=0, **options)
    write_s = time.perf_counter() - t0
    t0 = time.perf_counter()
    with McapSource(path, video_decoder=h264_decoder) as replay:
        got = list(replay)
        damaged = len(replay.report.damaged)
    read_s = time.perf_counter() - t0
    assert [(g.camera, g.capture_ns) for g in got] == [(f.camera, f.capture_ns) for f in frames], label
    psnr = np.array([cv2.PSNR(f.image, g.image) for f, g in zip(frames, got, strict=True)])
    size = path.stat().st_size
    return {
        "file_bytes": size,
        "bytes_per_frame": size / len(frames),
        "psnr_db_mean": float(psnr.mean()),
        "psnr_db_min": float(psnr.min()),
        "write_fps": len(frames) / write_s,
        "replay_fps": len(frames) / read_s,
        "frames": len(frames),
        "damaged": damaged,
        "samples": dict(stats.samples),
    }


def _frame_sets(seconds: float):
    from teleview.sensors import Frame
    from teleview.sources import open_source

    sim = open_source(f"sim:duration={seconds},lidar=off")
    yield "sim", [s for s in sim if isinstance(s, Frame)], sim.rig
    root = DATA / "kitti" / "object"
    if root.is_dir():
        kitti = open_source(f"kitti:{root}")
        yield "kitti_object", [s for s in kitti if isinstance(s, Frame)], kitti.rig


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--seconds", type=float, default=4.0, help="seconds of sim capture time")
    ap.add_argument("--quantizers", default="14,16,18,20,22,23,24,26,28,30")
    args = ap.parse_args()
    from teleview.sources.video import DEFAULT_PRESET, DEFAULT_QUANTIZER, h264_encoder

    quantizers = [int(q) for q in args.quantizers.split(",")]
    if DEFAULT_QUANTIZER not in quantizers:
        quantizers.append(DEFAULT_QUANTIZER)
    results = {}
    with tempfile.TemporaryDirectory() as td:
        tmp = Path(td)
        for name, frames, rig in _frame_sets(args.seconds):
            jpeg = _measure(frames, rig, tmp, f"{name}_jpeg", image_format="jpeg", jpeg_quality=90)
            h264 = {
                q: _measure(
                    frames, rig, tmp, f"{name}_h264_q{q}", image_format="h264", video_encoder=h264_encoder(q)
                )
                for q in sorted(quantizers)
            }
            equal = [q for q, r in h264.items() if abs(r["psnr_db_mean"] - jpeg["psnr_db_mean"]) <= 1.0]
            best = min(equal, key=lambda q: h264[q]["file_bytes"]) if equal else None
            results[name] = {
                "frames": len(frames),
                "cameras": sorted({f.camera for f in frames}),
                "sizes_px": sorted({f"{f.width}x{f.height}" for f in frames}),
                "jpeg_q90": jpeg,
                "h264": {str(q): r for q, r in h264.items()},
                "h264_default_quantizer": DEFAULT_QUANTIZER,
                "equal_psnr_quantizer": best,
                "size_ratio_jpeg_over_h264_at_equal_psnr": (
                    jpeg["file_bytes"] / h264[best]["file_bytes"] if best is not None else None
                ),
                "psnr_difference_db_at_equal_psnr": (
                    h264[best]["psnr_db_mean"] - jpeg["psnr_db_mean"] if best is not None else None
                ),
                "size_ratio_at_default_quantizer": jpeg["file_bytes"] / h264[DEFAULT_QUANTIZER]["file_bytes"],
                "psnr_difference_db_at_default_quantizer": h264[DEFAULT_QUANTIZER]["psnr_db_mean"]
                - jpeg["psnr_db_mean"],
                "target_5x_met": bool(
                    best is not None and jpeg["file_bytes"] / h264[best]["file_bytes"] >= 5.0
                ),
            }
            r = results[name]
            print(
                f"{name}: {len(frames)} frames; jpeg q90 {jpeg['file_bytes'] / 1e6:.2f} MB, "
                f"{jpeg['psnr_db_mean']:.2f} dB; h264 q{best} "
                + (
                    f"{h264[best]['file_bytes'] / 1e6:.3f} MB, {h264[best]['psnr_db_mean']:.2f} dB: "
                    f"{r['size_ratio_jpeg_over_h264_at_equal_psnr']:.1f}x smaller"
                    if best is not None
                    else "none within 1 dB"
                )
            )
    payload = {
        "benchmark": "recording",
        "what": "file size and PSNR against the source frames: JPEG q90 recordings and H.264 recordings "
        "(x264 constant quality, preset "
        + DEFAULT_PRESET
        + ", High profile, no B-frames) of the same frames",
        **environment(("numpy", "opencv-contrib-python-headless", "mcap", "rosbags")),
        "results": results,
    }
    print(f"wrote {write('recording', payload)}")


if __name__ == "__main__":
    main()
