"""Topology files: a good one parses; each kind of fault fails before anything starts, naming the line.

Expected line numbers are found independently by searching the test's own TOML text for the offending line.
"""

from __future__ import annotations

from pathlib import Path

import pytest

from teleview.transport.pipelines import ENCODERS
from teleview.transport.topology import TopologyError, load_topology, parse_topology

EXAMPLES = Path(__file__).resolve().parent.parent / "examples"

GOOD = """\
[hosts.site]
address = "127.0.0.1"

[hosts.op]
address = "127.0.0.2"

[codecs.h264]
encoder = "x264enc"
bitrate_kbps = 2000

[nodes.cam]
kind = "camera"
host = "site"
source = "pattern:320x240@25"
cameras = ["c0", "c1"]
codec = "h264"

[nodes.cloud]
kind = "cloud"
host = "site"

[nodes.view]
kind = "display"
host = "op"

[[streams]]
camera = "c0"
from = "cam"
to = "cloud"
port = 6000

[[streams]]
camera = "c1"
from = "cam"
to = "view"
port = 6002

[[streams]]
camera = "c0"
from = "cloud"
to = "view"
port = 6004
transcode = { width = 160, height = 120 }
"""


def line_of(text: str, needle: str, nth: int = 1) -> int:
    hits = [i for i, ln in enumerate(text.splitlines(), 1) if needle in ln]
    return hits[nth - 1]


def fails(text: str, *words: str) -> str:
    with pytest.raises(TopologyError) as exc:
        parse_topology(text, "t.toml")
    msg = str(exc.value)
    for w in words:
        assert w in msg, f"{w!r} not in {msg!r}"
    return msg


def test_transport_topology_good_file_parses_into_links():
    t = parse_topology(GOOD, "t.toml")
    assert set(t.nodes) == {"cam", "cloud", "view"}
    assert t.nodes["cam"].codec.bitrate_kbps == 2000
    (s,) = [s for s in t.streams_from("cam") if s.camera == "c1"]
    link = t.link(s)
    assert (link.host, link.port, link.protocol) == ("127.0.0.2", 6002, "udp")  # the receiver's address
    (tc,) = [s for s in t.streams_from("cloud")]
    assert tc.transcode[:2] == (160, 120)


@pytest.mark.parametrize("name", sorted(p.name for p in EXAMPLES.glob("topology*.toml")))
def test_transport_topology_examples_are_valid(name, monkeypatch):
    monkeypatch.setenv("TELEVIEW_SRT_KEY", "example-passphrase")
    t = load_topology(EXAMPLES / name)
    assert t.streams and t.nodes


def test_transport_topology_unknown_node_names_the_line():
    bad = GOOD.replace('to = "view"\nport = 6002', 'to = "viewer"\nport = 6002')
    msg = fails(bad, "unknown node 'viewer'", "view")
    where = line_of(bad, 'to = "viewer"')
    assert msg.startswith(f"t.toml:{where}:")


def test_transport_topology_port_clash_names_both_lines():
    bad = GOOD.replace("port = 6004", "port = 6002")
    msg = fails(bad, "port 6002", "already used")
    assert msg.startswith(f"t.toml:{line_of(bad, 'port = 6002', 2)}:")
    assert f"line {line_of(bad, '[[streams]]', 2)}" in msg


def test_transport_topology_a_host_listens_on_its_address_or_its_bind():
    t = parse_topology(
        GOOD.replace('address = "127.0.0.2"\n', 'address = "203.0.113.9"\nbind = "127.0.0.2"\n')
    )
    (s,) = [s for s in t.streams_from("cam") if s.camera == "c1"]
    assert t.link(s).host == "203.0.113.9"  # where the camera sends
    assert t.bind_address("view") == "127.0.0.2"  # where the display listens
    assert t.bind_address("cam") == t.address("cam") == "127.0.0.1"


def test_transport_topology_same_port_on_another_host_is_fine():
    ok = GOOD.replace("port = 6000", "port = 6002")  # 6000 is on site (cloud), 6002 on op: no clash
    parse_topology(ok, "t.toml")


def test_transport_topology_codec_not_installed():
    from teleview.transport.gst import element_available

    absent = [e for e in ENCODERS if not element_available(e)]
    if not absent:
        pytest.skip("every known encoder is installed here")
    bad = GOOD.replace('encoder = "x264enc"', f'encoder = "{absent[0]}"')
    msg = fails(bad, absent[0], "not installed")
    assert msg.startswith(f"t.toml:{line_of(bad, absent[0])}:")


@pytest.mark.parametrize(
    "old,new,words",
    [
        ('kind = "cloud"', 'kind = "relay"', ["kind must be one of"]),
        ('host = "op"', 'host = "operator"', ["unknown host 'operator'"]),
        ("bitrate_kbps = 2000", "bitrate_kbps = -5", ["bitrate_kbps"]),
        ("bitrate_kbps = 2000\n", "bitrate_kbps = 2000\nvbv_buf_ms = 0\n", ["vbv_buf_ms must be an integer"]),
        (
            'encoder = "x264enc"\n',
            'encoder = "nvh264enc"\nvbv_buf_ms = 80\n',
            ["vbv_buf_ms applies to x264enc only, not 'nvh264enc'"],
        ),
        ('cameras = ["c0", "c1"]', 'cameras = ["c0", "c1"]\ncolour = "red"', ["unknown field 'colour'"]),
        ("port = 6000", "port = 80", ["port must be an integer in [1024, 65535]"]),
        ('camera = "c1"', 'camera = "c9"', ["has no camera 'c9'"]),
        ("transcode = { width = 160, height = 120 }", "transcode = { width = 161, height = 120 }", ["even"]),
        ('address = "127.0.0.2"', 'address = "operator.example"', ["must be an IP address"]),
        ('address = "127.0.0.2"\n', 'address = "127.0.0.2"\nbind = "here"\n', ["bind must be an IP address"]),
        ("port = 6002\n", 'port = 6002\npassphrase = "secret-key-1234"\n', ["needs protocol = 'srt'"]),
    ],
)
def test_transport_topology_field_errors(old, new, words):
    bad = GOOD.replace(old, new, 1)
    assert bad != GOOD
    msg = fails(bad, *words)
    first = new.splitlines()[-1] if "\n" in new else new
    assert msg.startswith(f"t.toml:{line_of(bad, first)}:"), msg


def test_transport_topology_codec_fields_reach_the_encoder():
    """Every Codec field a topology may set is used (none silently does nothing), the decoder override too."""
    t = parse_topology(
        GOOD.replace("bitrate_kbps = 2000\n", "bitrate_kbps = 2000\nvbv_buf_ms = 250\n"), "t.toml"
    )
    assert t.nodes["cam"].codec.vbv_buf_ms == 250
    from teleview.transport.pipelines import encoder_desc

    assert "vbv-buf-capacity=250" in encoder_desc(t.nodes["cam"].codec)
    t2 = parse_topology(
        GOOD.replace('codec = "h264"', 'codec = "h264"\ndecoder = "avdec_h264"').replace(
            "bitrate_kbps = 2000\n", "bitrate_kbps = 2000\nvbv_buf_ms = 250\n"
        ),
        "t.toml",
    )
    assert t2.nodes["cam"].codec.vbv_buf_ms == 250 and t2.nodes["cam"].codec.bitrate_kbps == 2000


def test_transport_topology_cloud_must_receive_what_it_sends():
    bad = GOOD.replace('camera = "c0"\nfrom = "cloud"', 'camera = "c1"\nfrom = "cloud"')
    fails(bad, "no stream named 'c1' arrives")


def test_transport_topology_not_toml_and_missing_file(tmp_path):
    fails("[hosts\naddress=1", "not valid TOML")
    with pytest.raises(TopologyError, match=r"nope\.toml: file not found \(expected a topology TOML file\)"):
        load_topology(tmp_path / "nope.toml")


def test_transport_topology_srt_passphrase_from_environment(monkeypatch):
    text = GOOD.replace("port = 6002\n", 'port = 6002\nprotocol = "srt"\npassphrase_env = "TV_TEST_KEY"\n')
    monkeypatch.delenv("TV_TEST_KEY", raising=False)
    fails(text, "TV_TEST_KEY", "not set")
    monkeypatch.setenv("TV_TEST_KEY", "short")
    fails(text, "10 to 79 characters")
    monkeypatch.setenv("TV_TEST_KEY", "a-long-enough-key")
    t = parse_topology(text, "t.toml")
    (s,) = [s for s in t.streams if s.protocol == "srt"]
    assert t.link(s).passphrase == "a-long-enough-key"


@pytest.mark.parametrize("argv", [["node", "cam", "--topology"], ["stream", "up"]])
def test_transport_cli_refuses_a_bad_topology_before_starting(argv, tmp_path):
    from typer.testing import CliRunner

    from teleview.cli.main import app

    bad = GOOD.replace("port = 6004", "port = 6002")
    path = tmp_path / "bad.toml"
    path.write_text(bad)
    r = CliRunner().invoke(app, [*argv, str(path)])
    assert r.exit_code == 2
    out = r.output + (r.stderr if r.stderr_bytes is not None else "")
    assert f"bad.toml:{line_of(bad, 'port = 6002', 2)}: " in out and "already used" in out


@pytest.mark.parametrize(
    "spec", ["pattern:100000x100000@25", "pattern:320x240@1000", "pattern:321x240@25", "pattern:8x8"]
)
def test_transport_topology_pattern_sizes_checked_before_anything_starts(spec):
    """The pattern camera's size and rate are checked with the topology (file and line named), not when the
    camera node is already running."""
    msg = fails(GOOD.replace("pattern:320x240@25", spec), "t.toml:", "16 to 16384 pixels", spec)
    assert "source" in msg
