"""GStreamer pipeline descriptions for the three node kinds: encode-and-send, receive-and-decode, relay/transcode.

Everything here builds ``gst-launch`` syntax strings from small frozen configs, so a pipeline can be printed, tested
and started by hand. Capture time travels as the NTP-64 RTP header extension (:mod:`.capture_time`): payloaders get
the extension added after parsing (:func:`add_capture_time_extension`); depayloaders create it from the ``extmap-1``
field of the receive caps.
"""

from __future__ import annotations

from dataclasses import dataclass

from .addresses import sender_address, udp_socket, url_host
from .capture_time import EXT_ID, EXT_URI, make_extension

__all__ = [
    "Codec",
    "Link",
    "ENCODERS",
    "DECODERS",
    "RTP_CAPS",
    "encoder_desc",
    "sender_desc",
    "sink_desc",
    "receiver_src_desc",
    "decoder_desc",
    "add_capture_time_extension",
    "pick_encoder",
    "encoder_works",
]

#: caps of every teleview video stream on the wire (H.264 in RTP, payload 96, capture time in extension id 1;
#: the receiver answers loss with RTCP PLI, RFC 4585 "nack pli": see :mod:`.keyframes`)
RTP_CAPS = (
    "application/x-rtp,media=video,clock-rate=90000,encoding-name=H264,payload=96,"
    f"extmap-{EXT_ID}=(string){EXT_URI},rtcp-fb-nack-pli=(boolean)true"
)

#: encoded frames a receiver holds in front of its decoder before it drops the oldest (``receiver_dropped``): 10 at
#: 25 fps is 400 ms, longer than the ~100 ms stalls of this shared 2-core VM under load, which emptied the old
#: 5-frame queue; the decoder (about 20 x real time at 720p) catches up within a few frames
RX_QUEUE_FRAMES = 10

#: encoders teleview knows how to set for low latency; "auto" tries the hardware ones first
ENCODERS = ("x264enc", "nvh264enc", "vaapih264enc", "v4l2h264enc")
DECODERS = ("avdec_h264", "nvh264dec", "vaapih264dec", "v4l2h264dec", "openh264dec")


@dataclass(frozen=True)
class Codec:
    """H.264 encoder settings. ``keyint_frames`` bounds how long a receiver waits to recover after loss."""

    encoder: str = "x264enc"
    bitrate_kbps: int = 4000
    keyint_frames: int = 25
    decoder: str = "avdec_h264"
    #: x264 speed preset (x264enc only)
    preset: str = "ultrafast"
    #: x264enc rate-control buffer (VBV) in ms of the bitrate (x264enc only): how much larger than the average a
    #: frame may be. 600 (x264enc's default) lets a 720p keyframe at 4 Mbit/s reach ~180 KB; 80 caps it near
    #: 30 KB (and its encode time) but makes x264 spend the bits on P-frames instead (5 x larger on simple content,
    #: ~1.5 ms more to encode each): measured in benchmarks/results/transport.json ("encoder_vbv")
    vbv_buf_ms: int = 600


@dataclass(frozen=True)
class Link:
    """One hop on the network: protocol 'udp' (RTP/UDP) or 'srt' (RTP in SRT messages, optional AES passphrase).

    ``host``: the receiver's address (a sender sends there, a receiver binds to it); ``port`` the receiver's port;
    ``latency_ms``: the receiver's jitter-buffer (UDP) or SRT latency window.
    """

    host: str
    port: int
    protocol: str = "udp"
    passphrase: str | None = None
    latency_ms: int = 40


def pick_encoder(available, works=None) -> str:
    """The first hardware encoder that is installed (``available(name) -> bool``) and encodes a frame
    (``works(name) -> None``, or the reason it does not: :func:`encoder_works` by default), else x264enc.

    An installed element is not a working one (a GStreamer plugin can load on a machine whose GPU, driver or
    device node is missing or busy), so each candidate encodes one small frame before it is chosen; the reasons
    the others were passed over are logged."""
    import logging

    works = works or encoder_works
    for name in ("nvh264enc", "vaapih264enc", "v4l2h264enc"):
        if available(name):
            why = works(name)
            if why is None:
                return name
            logging.getLogger("teleview.transport").warning(
                "encoder %s is installed but unusable: %s", name, why
            )
    return "x264enc"


def encoder_works(name: str, timeout_s: float = 5.0) -> str | None:
    """None when encoder ``name`` turns one 320x240 test frame into H.264 here, else why not (not installed, the
    pipeline refused to start, an error, or no output within ``timeout_s``)."""
    from .gst import init

    Gst = init()
    if Gst.ElementFactory.find(name) is None:
        return f"GStreamer element {name!r} is not installed"
    try:
        enc = encoder_desc(Codec(encoder=name, bitrate_kbps=500))
    except ValueError as exc:
        return str(exc)
    desc = f"videotestsrc num-buffers=1 ! video/x-raw,width=320,height=240,framerate=25/1 ! {enc} ! fakesink"
    try:
        pipe = Gst.parse_launch(desc)
    except Exception as exc:  # noqa: BLE001 - GLib.Error names the element
        return f"cannot build a pipeline with it: {exc}"
    try:
        if pipe.set_state(Gst.State.PLAYING) == Gst.StateChangeReturn.FAILURE:
            msg = pipe.get_bus().timed_pop_filtered(0, Gst.MessageType.ERROR)
            return "it failed to start" + (f": {msg.parse_error()[0].message}" if msg else "")
        msg = pipe.get_bus().timed_pop_filtered(
            int(timeout_s * Gst.SECOND), Gst.MessageType.EOS | Gst.MessageType.ERROR
        )
        if msg is None:
            return f"no frame out within {timeout_s:g} s"
        if msg.type == Gst.MessageType.ERROR:
            return f"error: {msg.parse_error()[0].message}"
        return None
    finally:
        pipe.set_state(Gst.State.NULL)


def encoder_desc(codec: Codec, name: str = "enc") -> str:
    """Raw video in, H.264 byte-stream out (no B-frames, bounded GOP, SPS/PPS with every keyframe)."""
    k, br = int(codec.keyint_frames), int(codec.bitrate_kbps)
    if codec.encoder == "x264enc":
        # x264enc without I420 caps in front picks 4:4:4 (browsers and many decoders cannot play it)
        return (
            "videoconvert ! video/x-raw,format=I420 ! "
            f"x264enc name={name} tune=zerolatency speed-preset={codec.preset} bitrate={br} "
            f"key-int-max={k} bframes=0 aud=false vbv-buf-capacity={int(codec.vbv_buf_ms)} "
            "! video/x-h264,profile=constrained-baseline"
        )
    if codec.encoder == "nvh264enc":
        return f"videoconvert ! nvh264enc name={name} preset=low-latency-hq zerolatency=true bitrate={br} gop-size={k} bframes=0"
    if codec.encoder == "vaapih264enc":
        return f"videoconvert ! vaapih264enc name={name} rate-control=cbr bitrate={br} keyframe-period={k} max-bframes=0"
    if codec.encoder == "v4l2h264enc":
        return (
            f'videoconvert ! v4l2h264enc name={name} extra-controls="controls,video_bitrate={br * 1000},'
            f'h264_i_frame_period={k}" ! video/x-h264,level=(string)4'
        )
    raise ValueError(f"unknown encoder {codec.encoder!r}; teleview knows {list(ENCODERS)}")


def sink_desc(links: list[Link], name: str = "net", bind: str | None = None) -> str:
    """The network end of a sender: one RTP stream to each link (UDP fan-out in one multiudpsink).

    ``bind``: the local address the sender's sockets bind to (its own host's address); each SRT caller then gets a
    free local port on it (or on the address its receiver is reached through, on a host with several interfaces).
    None: the sinks bind where GStreamer puts them (a node attaches its own socket to the UDP sink)."""
    if not links:
        return "fakesink sync=false async=false"
    udp = [lk for lk in links if lk.protocol == "udp"]
    srt = [lk for lk in links if lk.protocol == "srt"]
    sinks = []
    if udp:
        clients = ",".join(f"{lk.host}:{lk.port}" for lk in udp)
        at = f" bind-address={bind}" if bind else ""
        sinks.append(f"multiudpsink name={name} clients={clients}{at} sync=false async=false")
    for i, lk in enumerate(srt):
        # libsrt binds a caller's local side only for a non-zero port: pick a free one on the address this link
        # leaves from (``bind``, or on a host with several interfaces the one its receiver is reached through)
        at = ""
        if bind:
            local = sender_address(bind, [lk.host])
            at = f" localaddress={local} localport={_free_udp_port(local)}"
        sinks.append(
            f"srtsink name={name}_srt{i} uri=srt://{url_host(lk.host)}:{lk.port} mode=caller "
            f"latency={lk.latency_ms}{at} wait-for-connection=false sync=false async=false" + _srt_key(lk)
        )
    if len(sinks) == 1:
        return sinks[0]
    return f"tee name={name}_tee " + " ".join(
        f"{name}_tee. ! queue max-size-time=100000000 leaky=downstream ! {s}" for s in sinks
    )


def _free_udp_port(host: str) -> int:
    with udp_socket(host) as s:
        return s.getsockname()[1]


def _srt_key(lk: Link) -> str:
    if not lk.passphrase:
        return ""
    if not (10 <= len(lk.passphrase) <= 79):
        raise ValueError("SRT passphrase must be 10 to 79 characters (libsrt's rule)")
    return f' passphrase="{lk.passphrase}" pbkeylen=16'


def sender_desc(
    codec: Codec,
    links: list[Link],
    *,
    width: int,
    height: int,
    fps: float,
    name: str = "src",
    raw_format: str = "RGB",
    bind: str | None = None,
) -> str:
    """appsrc (RGB or I420 frames, capture time meta) -> encoder -> RTP payloader ``pay`` -> network (sockets on
    ``bind``, see :func:`sink_desc`)."""
    num, den = _fraction(fps)
    if raw_format not in ("RGB", "I420"):
        raise ValueError(f"raw_format must be 'RGB' or 'I420', got {raw_format!r}")
    colorimetry = ",colorimetry=bt601" if raw_format == "I420" else ""
    return (
        f"appsrc name={name} is-live=true format=time do-timestamp=false block=false max-bytes=0 "
        f"caps=video/x-raw,format={raw_format},width={width},height={height},framerate={num}/{den}{colorimetry} "
        f"! {encoder_desc(codec)} "
        f"! rtph264pay name=pay pt=96 config-interval=-1 aggregate-mode=zero-latency mtu=1200 ! {sink_desc(links, bind=bind)}"
    )


def receiver_src_desc(link: Link, name: str = "rx", *, parse: bool = True, guard: bool | None = None) -> str:
    """Network in, depayloaded H.264 out (``depay``, then ``parse`` unless ``parse=False``); the jitter buffer
    ``jb`` counts lost packets. The socket binds to ``link.host`` only (the receiver's own address), never to every
    interface unless that address is 0.0.0.0.

    ``guard``: put teleview's C RTP gate ``tvrtpguard`` (named ``guard``) in front of the jitter buffer; None: when
    it is built (``make native``). Without it :class:`.guard.RtpGuard` gates the packets from a Python pad probe."""
    if guard is None:
        from .gst import element_available

        guard = element_available("tvrtpguard")
    if link.protocol == "udp":
        src = f'udpsrc name={name} address={link.host} port={link.port} buffer-size=4194304 caps="{RTP_CAPS}"'
    elif link.protocol == "srt":
        # a listener binds localaddress:localport (the URI's host alone is not used for the bind)
        src = (
            f"srtsrc name={name} uri=srt://{url_host(link.host)}:{link.port} localaddress={link.host} "
            f"localport={link.port} mode=listener latency={link.latency_ms} keep-listening=true"
            + _srt_key(link)
            + f' ! capsfilter caps="{RTP_CAPS}"'
        )
    else:
        raise ValueError(f"unknown protocol {link.protocol!r}; expected 'udp' or 'srt'")
    jb_ms = link.latency_ms if link.protocol == "udp" else 0
    gate = " ! tvrtpguard name=guard pt=96" if guard else ""
    return (
        f"{src}{gate} ! rtpjitterbuffer name=jb latency={jb_ms} drop-on-latency=false do-lost=true "
        # request-keyframe: on a gap in sequence numbers the depayloader asks upstream for a keyframe (an upstream
        # GstForceKeyUnit event, turned into RTCP PLI by .keyframes.KeyframeRequester)
        "max-dropout-time=2000 ! rtph264depay name=depay request-keyframe=true "
        # a starved decoder must not make the delay grow: beyond RX_QUEUE_FRAMES waiting the oldest is dropped
        # (counted, and a keyframe requested); a count, not a time: timestamps jump at start-up and would drop the
        # first keyframe
        f"! queue name=rxq leaky=downstream max-size-buffers={RX_QUEUE_FRAMES} max-size-bytes=0 max-size-time=0"
        + (" ! h264parse name=parse" if parse else "")
    )


def decoder_desc(codec: Codec, name: str = "dec") -> str:
    """H.264 in, decoded raw video out; slice threading only, so the decoder holds no frames back."""
    if codec.decoder == "avdec_h264":
        # a frame it cannot decode cleanly (corrupt data, a stream joined between keyframes) makes it ask upstream
        # for a keyframe (GstForceKeyUnit -> RTCP PLI); meanwhile it keeps outputting concealed frames
        return (
            f"avdec_h264 name={name} thread-type=slice max-threads=2 output-corrupt=true max-errors=-1 "
            "automatic-request-sync-points=true automatic-request-sync-point-flags=corrupt-output"
        )
    return f"{codec.decoder} name={name}"


def add_capture_time_extension(pipeline, payloader: str = "pay") -> None:
    """Give the named payloader of a parsed pipeline the NTP-64 capture-time header extension."""
    pay = pipeline.get_by_name(payloader)
    if pay is None:
        raise ValueError(f"pipeline has no payloader named {payloader!r}")
    pay.emit("add-extension", make_extension())


def _fraction(fps: float) -> tuple[int, int]:
    from fractions import Fraction

    f = Fraction(fps).limit_denominator(1001)
    if f <= 0:
        raise ValueError(f"frame rate must be positive, got {fps}")
    return f.numerator, f.denominator
