"""Encoder selection: ``encoder = "auto"`` takes a hardware encoder only when it really encodes here.

Oracles: GStreamer's element registry (what is installed on this machine) and an actual one-frame encode; this
machine has no GPU, VA-API or V4L2 encoder, so the hardware path is exercised by claiming one is installed.
"""

from __future__ import annotations

import logging

import numpy as np
import pytest

pytest.importorskip("gi")

from teleview.transport.gst import element_available  # noqa: E402
from teleview.transport.pipelines import ENCODERS, encoder_works, pick_encoder  # noqa: E402


def test_transport_x264enc_encodes_a_frame():
    assert encoder_works("x264enc") is None


@pytest.mark.parametrize("name", [n for n in ENCODERS if n != "x264enc"])
def test_transport_hardware_encoder_not_installed_says_so(name):
    if element_available(name):
        pytest.skip(f"{name} is installed here")
    assert encoder_works(name) == f"GStreamer element {name!r} is not installed"


def test_transport_unknown_element_is_not_an_encoder_teleview_sets():
    assert "unknown encoder 'avdec_h264'" in encoder_works("avdec_h264")


def test_transport_auto_passes_over_an_installed_but_unusable_encoder(caplog):
    """A registry that lists every hardware encoder (as a machine with a plugin but no device would): each is
    tried for real, fails here, is logged with its reason, and auto falls back to x264enc."""
    with caplog.at_level(logging.WARNING, logger="teleview.transport"):
        assert pick_encoder(lambda name: True) == "x264enc"
    for name in ("nvh264enc", "vaapih264enc", "v4l2h264enc"):
        if not element_available(name):
            assert f"encoder {name} is installed but unusable" in caplog.text


def test_transport_auto_takes_the_first_working_hardware_encoder():
    order = []

    def works(name):
        order.append(name)
        return None if name == "vaapih264enc" else "no device"

    assert pick_encoder(lambda name: True, works) == "vaapih264enc"
    assert order == ["nvh264enc", "vaapih264enc"]


@pytest.mark.parametrize("width,height", [(66, 50), (622, 188), (98, 62), (64, 48)])
def test_transport_encoder_any_width_round_trips(width, height):
    """Widths whose RGB rows are not a multiple of 4 bytes (66, 622, 98) are padded as GStreamer lays
    RGB out; oracle: the decoded frame against the smooth test image (PSNR), which a row-skewed frame fails."""
    from teleview.transport.h264_decoder import H264Decoder
    from teleview.transport.h264_encoder import H264Encoder

    yy, xx = np.mgrid[0:height, 0:width]
    img = np.stack([xx * 255 // max(1, width - 1), yy * 255 // max(1, height - 1), (xx + yy) % 256 // 2], -1)
    img = img.astype(np.uint8)
    enc = H264Encoder(width, height, fps=25, bitrate_kbit_s=4000)
    dec = H264Decoder()
    try:
        chunks = []
        for i in range(3):
            chunks += enc.encode(img, i * 40_000_000)
        frames = [f for f in (dec.decode(c.data) for c in chunks) if f is not None]
    finally:
        enc.close()
        dec.close()
    assert frames, "no frame decoded"
    err = np.mean((frames[-1].astype(float) - img) ** 2)
    psnr = 10 * np.log10(255**2 / max(err, 1e-9))
    assert psnr > 30, psnr
