"""I420 -> RGB on the display's decode path against GStreamer's own videoconvert (the oracle), for packed and
padded plane layouts and for BT.601 (SD) and BT.709 (HD, GStreamer's default above 576 lines) colorimetry."""

from __future__ import annotations

import numpy as np
import pytest

from teleview.transport.display_node import i420_to_rgb
from teleview.transport.gst import init


def _pair(w: int, h: int, pattern: str):
    Gst = init()
    from gi.repository import GstVideo

    desc = (
        f"videotestsrc num-buffers=1 pattern={pattern} ! video/x-raw,format=I420,width={w},height={h} ! tee name=t "
        "t. ! queue ! appsink name=a sync=false "
        "t. ! queue ! videoconvert ! video/x-raw,format=RGB ! appsink name=b sync=false"
    )
    p = Gst.parse_launch(desc)
    p.set_state(Gst.State.PLAYING)
    try:
        sa = p.get_by_name("a").emit("try-pull-sample", 10 * Gst.SECOND)
        sb = p.get_by_name("b").emit("try-pull-sample", 10 * Gst.SECOND)
        vi = GstVideo.VideoInfo.new_from_caps(sa.get_caps())
        vb = GstVideo.VideoInfo.new_from_caps(sb.get_caps())
        ok, ia = sa.get_buffer().map(Gst.MapFlags.READ)
        ok2, ib = sb.get_buffer().map(Gst.MapFlags.READ)
        assert ok and ok2
        bt709 = vi.colorimetry.matrix == GstVideo.VideoColorMatrix.BT709
        rgb = i420_to_rgb(
            bytes(ia.data), vi.width, vi.height, list(vi.stride[:3]), list(vi.offset[:3]), bt709
        )
        ref = np.lib.stride_tricks.as_strided(
            np.frombuffer(bytes(ib.data), np.uint8), (h, w, 3), (vb.stride[0], 3, 1)
        ).copy()
        return rgb, ref, bt709, list(vi.stride[:3])
    finally:
        p.set_state(Gst.State.NULL)


@pytest.mark.parametrize(
    "w,h", [(1280, 720), (640, 360), (1242, 375), (101, 57)], ids=["hd-bt709", "packed", "padded", "odd"]
)
@pytest.mark.parametrize("pattern", ["smpte", "ball"])
def test_i420_to_rgb_matches_videoconvert(w, h, pattern):
    rgb, ref, bt709, strides = _pair(w, h, pattern)
    assert rgb.shape == (h, w, 3) and rgb.dtype == np.uint8
    assert bt709 == (h >= 720)  # the HD case really exercises the BT.709 path
    d = np.abs(rgb.astype(int) - ref)
    # rounding and chroma siting differ between the two converters: a few levels, more only at colour edges
    assert d.mean() < 2.5 and np.percentile(d, 95) <= 6, (d.mean(), np.percentile(d, 95))


def test_bt709_without_the_correction_would_be_visibly_wrong():
    """The BT.709 path is needed: decoding HD bars with BT.601 alone is off by far more than the tolerance."""
    import cv2

    from teleview.transport.display_node import _packed_i420

    rgb, ref, bt709, _ = _pair(1280, 720, "smpte")
    assert bt709
    Gst = init()
    p = Gst.parse_launch(
        "videotestsrc num-buffers=1 pattern=smpte ! video/x-raw,format=I420,width=1280,height=720 ! appsink name=a sync=false"
    )
    p.set_state(Gst.State.PLAYING)
    s = p.get_by_name("a").emit("try-pull-sample", 10 * Gst.SECOND)
    ok, info = s.get_buffer().map(Gst.MapFlags.READ)
    plain = cv2.cvtColor(_packed_i420(bytes(info.data), 1280, 720), cv2.COLOR_YUV2RGB_I420)
    p.set_state(Gst.State.NULL)
    assert np.abs(plain.astype(int) - ref).mean() > 2 * np.abs(rgb.astype(int) - ref).mean()
