"""H.264 for recordings: the GStreamer encoder and decoder of :mod:`teleview.transport`, handed to the MCAP writer
and reader (:mod:`teleview.sensors.mcap_io`), which sit below transport and may not import it.

``h264_encoder(quantizer=...)`` gives the ``video_encoder`` of :class:`~teleview.sensors.mcap_io.McapWriter`,
``h264_decoder`` the ``video_decoder`` of :class:`~teleview.sensors.mcap_io.McapSource`.
"""

from __future__ import annotations

from collections.abc import Callable

__all__ = ["h264_encoder", "h264_decoder", "DEFAULT_QUANTIZER", "DEFAULT_PRESET", "KEY_INTERVAL_S"]

#: x264's constant-quality setting for recordings (0-50, lower is better). benchmarks/bench_recording.py: at 23 the
#: PSNR equals JPEG quality 90's on the KITTI frames (29.7 dB both) and is 1.7 dB above it on the simulated cameras,
#: whose recording is then 29 times smaller than the JPEG one
DEFAULT_QUANTIZER = 23
#: x264's speed preset for recordings
DEFAULT_PRESET = "veryfast"
#: a key frame at least this often (seconds of video), so a replay can start near any point
KEY_INTERVAL_S = 2.0


def h264_encoder(
    quantizer: int = DEFAULT_QUANTIZER,
    speed_preset: str = DEFAULT_PRESET,
    key_interval_s: float = KEY_INTERVAL_S,
) -> Callable:
    """A factory ``(width, height, fps) -> encoder`` for ``McapWriter(image_format="h264")``: x264 at constant
    quality ``quantizer``, High profile without B-frames (as Foxglove plays it), SPS/PPS before every key frame."""
    from teleview.transport.h264_encoder import H264Encoder

    if not 0 <= int(quantizer) <= 50:
        raise ValueError(f"H.264 quantizer must be 0 to 50, got {quantizer}")

    def make(width: int, height: int, fps: float):
        return _Recorder(
            H264Encoder(
                width,
                height,
                fps=fps,
                key_interval=max(1, round(key_interval_s * fps)),
                quantizer=int(quantizer),
                speed_preset=speed_preset,
                profile="high",
            )
        )

    return make


class _Recorder:
    """The encoder with the matched colour conversion of :mod:`teleview.transport.h264_decoder` in front."""

    def __init__(self, encoder) -> None:
        self.encoder = encoder

    def encode(self, image, capture_ns: int):
        from teleview.transport.h264_decoder import rgb_to_i420

        if self.encoder.i420:
            image = rgb_to_i420(image)
        return self.encoder.encode(image, capture_ns)

    def pull(self, timeout_s: float = 1.0):
        return self.encoder.pull(timeout_s)

    def close(self) -> None:
        self.encoder.close()


def h264_decoder():
    """A new H.264 decoder (``McapSource(video_decoder=h264_decoder)``)."""
    from teleview.transport.h264_decoder import H264Decoder

    return H264Decoder()
