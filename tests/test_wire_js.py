"""The pages' shared wire module (console/static/common/wire.js) run in Node against the server's own encoder
(teleview.console.protocol.pack_chunk is the oracle for the header), and its clock against the offset arithmetic
of NTP's one-exchange estimate, bounded by the send times."""

from __future__ import annotations

import json
import shutil
import subprocess
from pathlib import Path

import pytest

from teleview.console.protocol import pack_chunk

WIRE = Path(__file__).resolve().parents[1] / "src/teleview/console/static/common/wire.js"
NODE = shutil.which("node")


def _node(script: str) -> dict:
    proc = subprocess.run(
        [NODE, "--input-type=module", "-e", f"import * as wire from {json.dumps(WIRE.as_uri())};\n{script}"],
        capture_output=True,
        text=True,
        timeout=60,
    )
    assert proc.returncode == 0, proc.stderr
    return json.loads(proc.stdout)


@pytest.mark.parametrize(
    "index,key,seq,capture_ns,send_ns",
    [
        (0, True, 1, 1_700_000_000_123_456_789, 1_700_000_000_200_000_000),
        (3, False, 2**32 - 1, 5_000, 9_999_000),
    ],
)
def test_read_chunk_matches_the_servers_header(index, key, seq, capture_ns, send_ns):
    payload = bytes(range(7))
    msg = pack_chunk(index, key, seq, capture_ns, send_ns, payload)
    out = _node(
        f"const b = Uint8Array.from({list(msg)}).buffer; const c = wire.readChunk(b);"
        "console.log(JSON.stringify({...c, data: Array.from(c.data)}));"
    )
    assert out == {
        "stream": index,
        "key": key,
        "seq": seq,
        "captureUs": capture_ns // 1000,
        "sentMs": (send_ns // 1000) / 1000,
        "data": list(payload),
    }


def test_clock_takes_the_smallest_round_trip_and_never_sits_below_the_send_times():
    # pongs: (client send ms, server ms, round trip ms); the page's clock is 500 ms behind the server's
    out = _node(
        """
        const c = new wire.Clock("10.0.0.2");
        const now = () => performance.timeOrigin + performance.now();
        const pong = (rtt, skew) => { const t0 = now() - rtt; return { client_ms: t0, server_ns: (t0 + rtt / 2 + 500 + skew) * 1e6 }; };
        c.onPong(pong(40, 15));   // a slow exchange: its middle is 15 ms off
        const first = c.offsetMs;
        c.onPong(pong(2, 0));     // the fast one wins
        const best = c.offsetMs;
        c.onPong(pong(30, -25));  // slower again: ignored
        const kept = c.offsetMs;
        c.onChunk({ sentMs: now() + 700 });  // a chunk sent 700 ms 'after' our now on our clock: offset >= 700
        const bounded = c.offsetMs;
        const same = new wire.Clock("127.0.0.1"); same.onPong(pong(2, 0)); same.onChunk({ sentMs: now() + 700 });
        console.log(JSON.stringify({ first, best, kept, bounded, same: same.offsetMs }));
        """
    )
    assert out["first"] == pytest.approx(515, abs=3)
    assert out["best"] == pytest.approx(500, abs=3)
    assert out["kept"] == out["best"]
    assert out["bounded"] >= 700 - 1
    assert out["same"] == 0  # same host: one wall clock, no offset
