// The console's wire protocol and clock, shared by the console page (app.js) and the immersive page.
//
// Binary messages: a 24-byte little-endian header (stream index u8, flags u8 (bit 0: key frame), reserved u16,
// sequence u32, capture time i64 ns, server send time i64 ns, both ns since the Unix epoch on the server's clock),
// then the Annex-B H.264 access unit. Text messages: JSON objects with a "type".
//
// Clock: on the same host the page and the server read the same wall clock, so no offset is estimated. Otherwise the
// offset comes from the ping with the smallest round trip, and never sits below what the chunks' send times prove
// (a chunk cannot arrive before it was sent).

export const HEADER_BYTES = 24;

// ws:// or wss:// to this page's own server, carrying the page's ?token= when it has one
export function socketUrl(loc = location) {
  const token = new URLSearchParams(loc.search).get("token");
  return `${loc.protocol === "https:" ? "wss" : "ws"}://${loc.host}/ws` + (token ? `?token=${encodeURIComponent(token)}` : "");
}

// the header of one binary message; data: the H.264 bytes (a view, no copy)
export function readChunk(buf) {
  const dv = new DataView(buf);
  return {
    stream: dv.getUint8(0),
    key: (dv.getUint8(1) & 1) === 1,
    seq: dv.getUint32(4, true),
    captureUs: Number(dv.getBigInt64(8, true) / 1000n),
    sentMs: Number(dv.getBigInt64(16, true) / 1000n) / 1000,
    data: new Uint8Array(buf, HEADER_BYTES),
  };
}

export class Clock {
  constructor(hostname = location.hostname) {
    this.sameHost = /^(127\.|localhost$|\[::1\]$|::1$)/.test(hostname);
    this.offsetMs = 0; // server clock minus this page's wall clock, ms
    this.minOffsetMs = -Infinity;
    this.bestRtt = Infinity;
  }
  // the server's wall clock now, ms since the epoch
  now() { return performance.timeOrigin + performance.now() + this.offsetMs; }
  // the server's wall clock at performance.now() reading t, ms since the epoch
  at(t) { return performance.timeOrigin + t + this.offsetMs; }
  ping() { return { type: "ping", client_ms: performance.timeOrigin + performance.now() }; }
  onPong(msg) {
    const t1 = performance.timeOrigin + performance.now();
    const rtt = t1 - msg.client_ms;
    if (this.sameHost || rtt >= this.bestRtt) return;
    this.bestRtt = rtt;
    this.offsetMs = Math.max(msg.server_ns / 1e6 - (msg.client_ms + t1) / 2, this.minOffsetMs);
  }
  onChunk(chunk) {
    if (this.sameHost) return;
    this.minOffsetMs = Math.max(this.minOffsetMs, chunk.sentMs - (performance.timeOrigin + performance.now()));
    this.offsetMs = Math.max(this.offsetMs, this.minOffsetMs);
  }
}

// Flow control: the page tells the server how many binary bytes it has taken, at most every ACK_MS; a page that
// falls behind (slow link, busy browser) then gets only what it can take, each stream skipping to its next key frame.
export const ACK_MS = 40;
export class Acker {
  constructor(send) { this.send = send; this.lastMs = 0; }
  maybe(bytes, force = false) {
    const t = performance.now();
    if (!force && t - this.lastMs < ACK_MS) return;
    this.lastMs = t;
    this.send({ type: "ack", bytes });
  }
}

// true when this browser's WebCodecs decodes `codec` (H.264 needs the system's FFmpeg in Firefox on Linux)
export async function codecSupported(codec) {
  try { return (await VideoDecoder.isConfigSupported({ codec, optimizeForLatency: true })).supported === true; } catch { return false; }
}

export function median(a) { if (!a.length) return null; const s = [...a].sort((x, y) => x - y); return s[Math.floor(s.length / 2)]; }

// what the page says when this browser cannot decode the stream's codec
export function unsupportedText(codec) {
  const firefox = /Firefox\//.test(navigator.userAgent);
  return `this browser cannot decode ${codec} (H.264) with WebCodecs` + (firefox
    ? ": Firefox on Linux needs the system's FFmpeg (Debian: apt install libavcodec59) and media.ffmpeg.enabled in about:config"
    : ": use current Chromium or Firefox");
}
