// teleview console: H.264 over one WebSocket, decoded with WebCodecs, drawn on canvases.
// Latency = the wall time at the animation frame that presents a decoded frame minus its capture time
// (the server's clock, offset by ping/pong where the page is on another host), per stream.
// The wire protocol, the clock and the flow-control acks: ./common/wire.js (shared with the immersive page).
import { Acker, Clock, codecSupported, median, readChunk, socketUrl, unsupportedText } from "/static/common/wire.js";

const clock = new Clock();
const state = { streams: [], byName: {}, clock, ws: null, hello: null, stats: null, codec: "avc1.42E01F", unsupported: null,
                takenBytes: 0, flow: null, tier: 0, display: {}, displayTimer: null };
// A chunk counts as taken once it is decoded and drawn (or left out), not when it arrives: a busy page's decode
// queue is backlog too (takenBytes: what the acks report).
const acker = new Acker(send);
// A tile with no new frame for this long is marked stale.
const STALE_MS = 2000;
const $ = (id) => document.getElementById(id);


function makeTile(info, index) {
  const first = info;
  const tile = document.createElement("div");
  tile.className = "tile" + (info.kind === "view" && state.hello.novel_views[info.name] ? " novel" : "");
  tile.dataset.stream = info.name;
  const title = document.createElement("h3");
  title.innerHTML = `<span>${info.name.replace(/_/g, " ")}</span><span class="meta"></span>`;
  const canvas = document.createElement("canvas");
  canvas.width = info.width; canvas.height = info.height;
  tile.append(title, canvas);
  $("tiles").append(tile);
  // the canvas holds the pixels it is shown with (its laid-out size on this screen, at most the stream's own):
  // drawing scales each frame once, and the page composites no more pixels than the screen shows
  const fit = () => {
    const info = (state.byName[tile.dataset.stream] || { info: first }).info;
    const shown = canvas.getBoundingClientRect().width * (window.devicePixelRatio || 1);
    if (info.kind === "view" && shown > 0) reportDisplay(info.name, shown);
    const k = Math.min(1, shown / info.width);
    const w = Math.max(2, Math.round(info.width * (k > 0 ? k : 1))), h = Math.max(2, Math.round(info.height * w / info.width));
    if (canvas.width !== w || canvas.height !== h) { canvas.width = w; canvas.height = h; }
  };
  fit();
  if (typeof ResizeObserver !== "undefined") new ResizeObserver(fit).observe(tile);
  tile.fit = fit;
  const s = { info, index, tile, canvas, ctx: canvas.getContext("2d", { alpha: false }), meta: title.querySelector(".meta"),
              decoder: null, haveKey: false, frames: 0, decoded: 0, presented: [], latencies: [], arrivals: [], ready: [], errors: 0,
              log: [], skipped: 0, lastShownMs: performance.now(), pending: [] };
  if (!state.unsupported) s.decoder = makeDecoder(s);
  if (tile.classList.contains("novel")) attachDrag(s);
  return s;
}

// The server encodes each view no wider than the widest page shows it: this page says how wide it shows each
// (device pixels), a moment after its layout settles.
function reportDisplay(name, px) {
  const w = Math.max(16, Math.min(16384, Math.round(px)));
  if (state.display[name] !== undefined && Math.abs(state.display[name] - w) < 8) return;
  state.display[name] = w;
  clearTimeout(state.displayTimer);
  state.displayTimer = setTimeout(() => send({ type: "display", streams: { ...state.display } }), 300);
}

// Decoded frames wait for the next display frame, one per display frame and stream: two that decode between display
// frames are both shown rather than the first drawn over unseen. At most READY_MAX wait; an older one is dropped then,
// so a page that falls behind shows the newest frames, not a growing queue.
const READY_MAX = 2;

function onDecoded(s, frame) {
  s.decoded++;
  s.ready.push(frame);
  while (s.ready.length > READY_MAX) s.ready.shift().close();
}

// A decoder that fails is closed, and a new one is made at the stream's next key frame (about one a second), never
// in a loop: a browser that cannot decode the codec at all is caught by checkCodec() and told on screen.
function makeDecoder(s) {
  const dec = new VideoDecoder({
    output: (frame) => {
      onDecoded(s, frame);
      taken(s, dec.decodeQueueSize === 0 ? s.pending.length : 1);
    },
    error: (e) => { s.errors++; s.haveKey = false; s.decoder = null; taken(s, s.pending.length); console.warn(s.info.name, e); },
  });
  dec.configure({ codec: state.codec, optimizeForLatency: true });
  return dec;
}

// n chunks of stream s handed to its decoder are done (drawn, or lost with a failed decoder)
function taken(s, n) {
  for (let i = 0; i < n && s.pending.length; i++) state.takenBytes += s.pending.shift();
}

function onChunk(buf) {
  const c = readChunk(buf);
  clock.onChunk(c);
  const s = state.streams[c.stream];
  if (!s) { state.takenBytes += buf.byteLength; return; }
  if (!decodeChunk(s, c, buf.byteLength)) state.takenBytes += buf.byteLength; // left out: taken at once
}

// true when the chunk went to the decoder (its bytes count as taken once it is drawn)
function decodeChunk(s, c, bytes) {
  const { key, captureUs } = c;
  s.arrivals.push(clock.now() - captureUs / 1000);
  if (s.arrivals.length > 100) s.arrivals.shift();
  if (!key && !s.haveKey) return false;
  if (!s.decoder) {
    if (state.unsupported) return false;
    taken(s, s.pending.length); // chunks of a closed decoder are done
    s.decoder = makeDecoder(s);
  }
  if (key) s.haveKey = true;
  if (s.decoder.state !== "configured") return false;
  if (s.decoder.decodeQueueSize > 4 && !key) { s.haveKey = false; s.skipped++; return false; } // behind: skip to the next key frame
  s.pending.push(bytes);
  s.decoder.decode(new EncodedVideoChunk({ type: key ? "key" : "delta", timestamp: captureUs, data: c.data }));
  return true;
}

function animate() {
  const now = clock.now();
  for (const s of state.streams) {
    const frame = s.ready.shift();
    if (frame) {
      s.ctx.drawImage(frame, 0, 0, s.canvas.width, s.canvas.height);
      const lat = now - frame.timestamp / 1000; // capture time, ms since the epoch
      frame.close();
      s.latencies.push(lat);
      if (s.latencies.length > 100) s.latencies.shift();
      s.log.push([performance.timeOrigin + performance.now(), lat]);
      if (s.log.length > 5000) s.log.shift();
      s.lastShownMs = performance.now();
      s.presented.push(performance.now());
      if (s.presented.length > 50) s.presented.shift();
      s.frames++;
      s.canvas.dataset.frames = String(s.frames);
    }
  }
  requestAnimationFrame(animate);
}

function fpsOf(s) {
  const p = s.presented;
  return p.length > 2 ? (p.length - 1) * 1000 / (p[p.length - 1] - p[0]) : 0;
}

function refreshReadouts() {
  const primary = state.streams.find((s) => s.info.kind === "camera") || state.streams[0];
  if (!primary) return;
  const lat = median(primary.latencies);
  $("latency").textContent = lat === null ? "–" : lat.toFixed(1);
  $("fps").textContent = fpsOf(primary).toFixed(1);
  const report = {};
  const t = performance.now();
  for (const s of state.streams) {
    const m = median(s.latencies);
    const stale = t - s.lastShownMs > STALE_MS;
    s.tile.classList.toggle("stale", stale);
    s.meta.textContent = stale ? `no frame for ${((t - s.lastShownMs) / 1000).toFixed(0)} s` : `${fpsOf(s).toFixed(1)} fps · ${m === null ? "–" : m.toFixed(0)} ms` + (state.tier ? " · low" : "");
    if (m !== null) report[s.info.name] = m;
  }
  send({ type: "latency_report", streams: report });
}

function renderStats(st) {
  state.stats = st;
  let drops = 0;
  const rows = st.streams.map((x) => {
    drops += x.dropped;
    return `<tr><td>${x.name}</td><td>${x.rate_hz.toFixed(1)}</td><td>${x.latency_ms ?? "–"}</td><td>${x.dropped}</td><td>${x.encode_ms ?? "–"}</td></tr>`;
  });
  $("streams").querySelector("tbody").innerHTML = rows.join("");
  $("drops").textContent = String(drops);
  $("stages").querySelector("tbody").innerHTML = Object.entries(st.stages_ms)
    .map(([k, v]) => `<tr><td>${k.replace(/_ms$/, "").replace(/_/g, " ")}</td><td>${v.toFixed(2)} ms</td></tr>`).join("");
  const rejected = Object.values(st.rejected || {}).reduce((a, b) => a + b, 0);
  const motion = st.motion ? ` · ego-motion (${st.motion.source}): ${st.motion.state}` : "";
  $("health").textContent = `lidar scans ${st.scans} · bad samples ${st.bad_samples} · clients ${st.clients} · rejected messages ${rejected}` + motion + (st.error ? ` · ERROR ${st.error}` : "");
  showFlow(st.client || null);
}

// What the server says about this page's own stream: degraded while it had to skip frames for this page.
function showFlow(flow) {
  state.flow = flow;
  const el = $("degraded");
  if (!el) return;
  const local = state.streams.reduce((n, s) => n + s.skipped, 0);
  const degraded = flow && flow.degraded;
  el.hidden = !degraded;
  if (degraded) el.textContent = (flow.tier ? "degraded: reduced size and quality, " : "degraded: ") +
    `this browser or its link cannot take every frame; skipping to key frames (${flow.skipped + local} skipped, backlog ${flow.backlog_ms.toFixed(0)} ms)`;
}

// One page at a time is in control (the server decides); the others watch and may take over.
function showControl(c) {
  state.control = c;
  const el = $("control");
  el.hidden = c.you;
  $("control-text").textContent = c.you ? "" : c.taken ? "Another page took control; this page is watching."
    : c.held ? "Another page is in control; this page is watching." : "Nobody is in control.";
  for (const input of $("toggles").querySelectorAll("input")) input.disabled = !c.you;
}

function ack(force) {
  for (const s of state.streams) if (!s.decoder || s.decoder.decodeQueueSize === 0) taken(s, s.pending.length);
  acker.maybe(state.takenBytes, force);
}

function buildControls(hello) {
  const toggles = $("toggles");
  toggles.innerHTML = "";
  for (const [name, on] of Object.entries(hello.augmentations)) {
    const label = document.createElement("label");
    label.innerHTML = `<input type="checkbox" id="toggle-${name}" ${on ? "checked" : ""}> ${name.replace(/_/g, " ")}`;
    label.querySelector("input").addEventListener("change", (e) => send({ type: "toggle", augmentation: name, enabled: e.target.checked }));
    toggles.append(label);
  }
  $("poses").textContent = Object.keys(hello.novel_views).join(", ") || "none";
}

function attachDrag(s) {
  const pose = { yaw_deg: 0, pitch_deg: 0, x_m: 0, y_m: 0, z_m: 0 };
  let last = null, pending = false;
  const clamp = (v, lo, hi) => Math.max(lo, Math.min(hi, v));
  const push = () => {
    if (pending) return;
    pending = true;
    setTimeout(() => { pending = false; if (state.control && state.control.you) send({ type: "novel_pose", view: s.info.name, ...pose }); }, 50);
  };
  s.canvas.addEventListener("pointerdown", (e) => { last = [e.clientX, e.clientY]; s.canvas.setPointerCapture(e.pointerId); });
  s.canvas.addEventListener("pointerup", () => { last = null; });
  s.canvas.addEventListener("pointermove", (e) => {
    if (!last) return;
    pose.yaw_deg = clamp(pose.yaw_deg + (e.clientX - last[0]) * 0.2, -60, 60);
    pose.pitch_deg = clamp(pose.pitch_deg - (e.clientY - last[1]) * 0.2, -30, 30);
    last = [e.clientX, e.clientY];
    push();
  });
  s.canvas.addEventListener("wheel", (e) => { e.preventDefault(); pose.x_m = clamp(pose.x_m - Math.sign(e.deltaY) * 0.25, -5, 5); push(); });
  s.pose = pose;
}

// WebCodecs without this codec (Firefox on Linux decodes H.264 only through the system's FFmpeg, libavcodec): say so
// on screen instead of showing blank tiles, and stop making decoders.
async function checkCodec(codec) {
  const ok = await codecSupported(codec);
  if (ok || codec !== state.codec) return;
  state.unsupported = unsupportedText(codec);
  for (const s of state.streams) { if (s.decoder && s.decoder.state !== "closed") s.decoder.close(); s.decoder = null; taken(s, s.pending.length); }
  $("status").textContent = state.unsupported;
  $("status").className = "status down";
  console.warn(state.unsupported);
}

function send(obj) { if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(obj)); }

function ping() { send(clock.ping()); }

function connect() {
  if (typeof VideoDecoder === "undefined") {
    $("status").textContent = "this browser lacks WebCodecs (use current Chromium or Firefox, over http://127.0.0.1 or https)";
    $("status").className = "status down";
    return;
  }
  const ws = new WebSocket(socketUrl());
  ws.binaryType = "arraybuffer";
  state.ws = ws;
  ws.onopen = () => { if (state.unsupported) return; $("status").textContent = "live"; $("status").className = "status live"; ping(); };
  ws.onclose = () => { if (!state.unsupported) $("status").textContent = "disconnected: retrying"; $("status").className = "status down"; setTimeout(connect, 1000); };
  state.takenBytes = 0;
  for (const s of state.streams) s.pending = [];
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { onChunk(ev.data); ack(false); return; }
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") {
      state.hello = msg; state.codec = msg.codec; state.display = {}; // a new session: say every width again
      checkCodec(msg.codec);
      $("tiles").innerHTML = "";
      for (const s of state.streams) for (const f of s.ready.splice(0)) f.close();
      state.streams = msg.streams.map(makeTile);
      state.byName = Object.fromEntries(state.streams.map((s) => [s.info.name, s]));
      buildControls(msg);
      showControl(msg.control || { you: true, held: true });
    } else if (msg.type === "tier") {  // the server moved this page to the full (0) or low (1) tier: new decoders at the next key frames
      state.tier = msg.tier;
      for (const s of state.streams) {
        if (s.decoder && s.decoder.state !== "closed") s.decoder.close();
        taken(s, s.pending.length);
        s.decoder = null; s.haveKey = false;
      }
    } else if (msg.type === "stream") {  // a stream changed size: new canvas size, a new decoder at its next key frame
      const s = state.byName[msg.name];
      if (s) {
        s.info = { ...s.info, ...msg };
        s.tile.fit();
        if (s.decoder && s.decoder.state !== "closed") s.decoder.close();
        taken(s, s.pending.length);
        s.decoder = null; s.haveKey = false;
      }
    } else if (msg.type === "control") {
      showControl(msg);
    } else if (msg.type === "stats") {
      renderStats(msg);
    } else if (msg.type === "pong") {
      clock.onPong(msg);
    } else if (msg.type === "error") {
      console.warn("server rejected a control message:", msg.message);
    }
  };
}

// for tests and for the curious: window.teleview.summary()
window.teleview = {
  state,
  summary: () => Object.fromEntries(state.streams.map((s) => [s.info.name, { frames: s.frames, decoded: s.decoded, latency_ms: median(s.latencies), arrival_ms: median(s.arrivals), decode_queue: s.decoder ? s.decoder.decodeQueueSize : 0, fps: fpsOf(s), errors: s.errors, skipped: s.skipped, stale: s.tile.classList.contains("stale") }])),
  // every presented frame since the last call: stream -> [[wall ms, capture->glass ms], ...]
  drain: () => Object.fromEntries(state.streams.map((s) => { const l = s.log; s.log = []; return [s.info.name, l]; })),
  flow: () => state.flow,
  // a decoded frame of stream `name`, as its decoder hands it over (tests)
  decodedFrame: (name, frame) => onDecoded(state.byName[name], frame),
  control: () => state.control,
  takeControl: () => send({ type: "take_control" }),
};
$("take-control").addEventListener("click", () => send({ type: "take_control" }));

connect();
requestAnimationFrame(animate);
setInterval(refreshReadouts, 1000);
setInterval(ping, 2000);
setInterval(() => ack(true), 100);
