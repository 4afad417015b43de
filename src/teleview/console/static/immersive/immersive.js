// teleview immersive mode: each eye's camera stream painted on its own projection sphere (three.js), the
// depth-aiding AR (A1 target indicator, A2 grid map, A3 XYZ distance) drawn per eye, WebXR for a headset and a
// desktop preview (side by side, anaglyph, drag to look) without one.
//
// World frame: the task arena's (z up), as the server sends it. Each eye's sphere keeps its camera's orientation and
// follows the eye, so head motion is rendered every display frame while the textures update at the video's rate.
// Latency: capture -> screen per presented stereo frame; control -> motion from a drive input to the first presented
// frame whose state has applied it and shows the vehicle moved. Both use the server's clock (ping/pong offset where
// the page is on another host; none on the same host, where both read the same wall clock).
// The preview draws only when something on it changed (a new video frame, the head, the AR, the window), so the
// display loop stays idle between camera frames and a new frame is drawn at the next display frame; a headset's
// session, and ?render=always, draw every display frame.
import * as THREE from "/static/vendor/three.module.js";
// the wire protocol, the clock and the flow-control acks, shared with the console page
import { Acker, Clock, codecSupported, median, readChunk, socketUrl, unsupportedText } from "/static/common/wire.js";

const params = new URLSearchParams(location.search);
const clock = new Clock();
const MAGENTA = 0xff00ff; // A1 marker: the scene never uses it, so tests can find it
const $ = (id) => document.getElementById(id);
const RENDER_ALWAYS = params.get("render") === "always";
const push = (a, v, n = 200) => { a.push(v); if (a.length > n) a.shift(); };
// per stereo frame: capture, server send (header), arrival, decoded, drawn into the texture, presented
function traceOf(captureUs) {
  let t = state.trace.get(captureUs);
  if (!t) { t = { capture: captureUs / 1000 }; state.trace.set(captureUs, t); if (state.trace.size > 300) state.trace.delete(state.trace.keys().next().value); }
  return t;
}

const state = {
  ws: null, hello: null, task: null, clock, codec: "avc1.42E01F",
  frameStates: new Map(), shown: null, toMeasure: null,
  viewpoint: "overhead", augmentation: "A1", mode: "sbs", yaw: 0, pitch: 0,
  seq: 0, command: [0, 0], pendingInput: null, xrSupported: false, xr: false,
  study: null, presented: 0, presentTimes: [], videoLatency: [], controlLatency: [], controlLatencyNextFrame: [], lastDrawn: null, frameMs: [], renderMs: [], lastRaf: null,
  rejected: 0, errors: 0, unsupported: null, arrival: [], decoded: [], controlSplit: [], video: null, stereoIndex: 0, skipped: 0,
  frameQueue: [], dropped: 0,
  dirty: true, rendered: 0, displayFrames: 0, trace: new Map(), // capture_us -> where each stereo frame was when (server-clock ms): see traceOf()
  rxBytes: 0, flow: null,
};
// Flow control, as on the console; this page counts a chunk as taken when it arrives (it renders every display
// frame, so its decode queue is not where a backlog grows)
const acker = new Acker(send);
function ack(force) { acker.maybe(state.rxBytes, force); }
const nowServerMs = () => clock.now();

// -- three.js scene -----------------------------------------------------------------------------------------------
const canvas = $("view");
// no preserveDrawingBuffer: an undrawn display frame keeps showing the last drawing without a copy per frame; no
// depth or stencil buffer (nothing is depth tested: the spheres, the AR and the map are drawn in order)
// A browser without WebGL (headless Firefox on Linux has no GL driver; a blocklisted GPU) gets no renderer: the page
// says why, shows the stereo video flat (each eye's camera image side by side, the A1 target marked) and still
// drives, instead of stopping at a module-level exception with a blank page.
let renderer = null, glError = null;
canvas.addEventListener("webglcontextcreationerror", (e) => { glError = glError || e.statusMessage; }, { once: true });
try {
  renderer = new THREE.WebGLRenderer({ canvas, antialias: false, depth: false, stencil: false });
} catch (e) {
  glError = (glError || String(e && e.message ? e.message : e)).replace(/\s+/g, " ").trim();
}
const flat = renderer ? null : canvas.getContext("2d");
// ?scale=0.5 renders the preview at half resolution (software WebGL on a small CPU); 1 by default
const RENDER_SCALE = Math.max(0.25, Math.min(2, Number(params.get("scale")) || 1));
if (renderer) {
  // Colour: the decoded video is already display sRGB, so its bytes pass through unconverted (textures NoColorSpace,
  // output "linear"): no sRGB decode and re-encode per pixel, which software WebGL pays dearly for
  renderer.outputColorSpace = THREE.LinearSRGBColorSpace;
  renderer.setPixelRatio(RENDER_SCALE);
  renderer.autoClear = false;
}
const scene = new THREE.Scene();
scene.background = new THREE.Color(0x000000);
const LAYER = { left: 1, right: 2 };
const cams = { left: new THREE.PerspectiveCamera(60, 1, 0.05, 200), right: new THREE.PerspectiveCamera(60, 1, 0.05, 200) };
for (const [eye, cam] of Object.entries(cams)) { cam.matrixAutoUpdate = false; cam.layers.set(0); cam.layers.enable(LAYER[eye]); }
const FLIP = new THREE.Matrix4().makeScale(1, -1, -1); // OpenCV camera axes -> three.js camera axes
const world = new THREE.Group(); // the arena's frame; in XR it is placed so the first head pose is the cameras'
world.matrixAutoUpdate = false;
scene.add(world);
const views = {}; // viewpoint -> { left: {group, ring, label}, right: ..., base, centre, baseline, vfov }

function eyeTexture(name, w, h) {
  const c = document.createElement("canvas");
  c.width = w; c.height = h;
  const ctx = c.getContext("2d", { willReadFrequently: true }); // CPU-backed: no GPU read-back per upload
  ctx.fillStyle = "#202020"; ctx.fillRect(0, 0, w, h);
  const tex = new THREE.CanvasTexture(c);
  tex.colorSpace = THREE.NoColorSpace; // display bytes, passed through (see outputColorSpace)
  tex.generateMipmaps = false;
  tex.minFilter = THREE.LinearFilter;
  return { canvas: c, ctx, tex };
}

function labelSprite(layer) {
  const c = document.createElement("canvas");
  c.width = 512; c.height = 96;
  const tex = new THREE.CanvasTexture(c);
  tex.colorSpace = THREE.NoColorSpace;
  const sprite = new THREE.Sprite(new THREE.SpriteMaterial({ map: tex, depthTest: false, transparent: true }));
  sprite.renderOrder = 11;
  sprite.layers.set(layer);
  sprite.userData = { canvas: c, ctx: c.getContext("2d"), tex };
  return sprite;
}

function buildViews(task) {
  for (const [name, vp] of Object.entries(task.viewpoints)) {
    // vfov: the camera's; hfov / vfovImage: the angles its whole image spans (the preview fits them in each eye)
    const v = { baseline: vp.baseline_m, vfov: vp.vfov_deg, hfov: vp.hfov_deg || null, vfovImage: vp.vfov_image_deg || vp.vfov_deg };
    for (const eye of ["left", "right"]) {
      const e = vp[eye];
      const geo = new THREE.BufferGeometry();
      geo.setAttribute("position", new THREE.Float32BufferAttribute(e.mesh.positions, 3));
      // one side-by-side texture: the left eye samples its left half, the right eye its right half
      const uvs = e.mesh.uvs.map((x, i) => (i % 2 === 0 ? (eye === "left" ? 0.5 * x : 0.5 + 0.5 * x) : x));
      geo.setAttribute("uv", new THREE.Float32BufferAttribute(uvs, 2));
      geo.setIndex(e.mesh.indices);
      const mesh = new THREE.Mesh(geo, new THREE.MeshBasicMaterial({ map: state.video.tex, side: THREE.DoubleSide, depthWrite: false }));
      mesh.layers.set(LAYER[eye]);
      const group = new THREE.Group();
      group.matrixAutoUpdate = false;
      group.add(mesh);
      const ring = new THREE.Mesh(new THREE.RingGeometry(0.55, 1.0, 40),
        new THREE.MeshBasicMaterial({ color: MAGENTA, side: THREE.DoubleSide, depthTest: false }));
      ring.renderOrder = 10; ring.layers.set(LAYER[eye]); ring.visible = false;
      const label = labelSprite(LAYER[eye]); label.visible = false;
      group.add(ring, label);
      world.add(group);
      const m = new THREE.Matrix4().set(...e.world_from_sphere);
      v[eye] = { group, ring, label, worldFromSphereRot: m.clone().setPosition(0, 0, 0), centre: new THREE.Vector3().setFromMatrixPosition(m) };
    }
    v.base = v.left.worldFromSphereRot; // the head's home orientation: the cameras' (OpenCV axes)
    v.centre = v.left.centre.clone().add(v.right.centre).multiplyScalar(0.5);
    views[name] = v;
  }
}

// A2: a head-locked grid map in front of both eyes (same 3D place for both, so it fuses at its own depth)
const hud = new THREE.Group();
hud.matrixAutoUpdate = false;
const gridCanvas = document.createElement("canvas"); gridCanvas.width = gridCanvas.height = 256;
const gridTex = new THREE.CanvasTexture(gridCanvas); gridTex.colorSpace = THREE.NoColorSpace;
const gridPlane = new THREE.Mesh(new THREE.PlaneGeometry(0.32, 0.32), new THREE.MeshBasicMaterial({ map: gridTex, depthTest: false, transparent: true, opacity: 0.92 }));
gridPlane.position.set(-0.42, -0.2, -1.2); gridPlane.renderOrder = 12; gridPlane.visible = false;
hud.add(gridPlane);
world.add(hud);

function drawGrid(grid, active, reached) {
  const g = gridCanvas.getContext("2d"), n = 2 * grid.half_cells, s = 256 / n;
  g.fillStyle = "rgba(20,20,30,0.85)"; g.fillRect(0, 0, 256, 256);
  g.strokeStyle = "#556"; g.lineWidth = 1;
  for (let i = 0; i <= n; i++) { g.beginPath(); g.moveTo(i * s, 0); g.lineTo(i * s, 256); g.stroke(); g.beginPath(); g.moveTo(0, i * s); g.lineTo(256, i * s); g.stroke(); }
  grid.cells.forEach(([r, c], k) => {
    if (r < 0) return;
    g.fillStyle = k === active ? "#ff8c0d" : (k < 0 ? "#fff" : "#5a74c0");
    if (reached.has(k)) g.fillStyle = "#33bf4d";
    g.beginPath(); g.arc((c + 0.5) * s, (r + 0.5) * s, s * 0.42, 0, 2 * Math.PI); g.fill();
  });
  const cx = grid.half_cells * s, cy = grid.half_cells * s; // the vehicle: at the centre, forward = up
  g.fillStyle = "#ffe64d"; g.beginPath(); g.moveTo(cx, cy - s); g.lineTo(cx - s * 0.6, cy + s * 0.6); g.lineTo(cx + s * 0.6, cy + s * 0.6); g.fill();
  gridTex.needsUpdate = true;
}

function drawLabel(sprite, xyz) {
  const { ctx, canvas: c, tex } = sprite.userData;
  ctx.clearRect(0, 0, c.width, c.height);
  ctx.fillStyle = "rgba(10,10,20,0.75)"; ctx.fillRect(0, 0, c.width, c.height);
  ctx.fillStyle = "#7ff"; ctx.font = "bold 40px monospace"; ctx.textBaseline = "middle";
  const f = (v) => (v >= 0 ? "+" : "") + v.toFixed(2);
  ctx.fillText(`X${f(xyz[0])} Y${f(xyz[1])} Z${f(xyz[2])} m`, 14, c.height / 2);
  tex.needsUpdate = true;
}

// -- per-frame AR state -------------------------------------------------------------------------------------------
const reachedSet = new Set();
function applyFrameState(fs) {
  if (fs.touched !== null && fs.touched !== undefined) reachedSet.add(fs.touched);
  for (const [name, v] of Object.entries(views)) for (const eye of ["left", "right"]) v[eye].group.visible = name === fs.viewpoint;
  const v = views[fs.viewpoint];
  const aug = state.augmentation;
  for (const eye of ["left", "right"]) {
    const a = fs.anchors && fs.anchors[eye];
    const { ring, label } = v[eye];
    ring.visible = !!a && aug === "A1";
    label.visible = !!a && aug === "A3" && !!fs.xyz_m;
    if (!a) continue;
    const off = new THREE.Vector3(...a.offset_in_sphere_m), dist = off.length();
    // A1: a ring facing the eye on the eye's ray through the target's pixel, at the stereo depth
    ring.position.copy(off);
    ring.quaternion.setFromUnitVectors(new THREE.Vector3(0, 0, 1), off.clone().multiplyScalar(-1 / dist));
    ring.scale.setScalar(0.018 * dist);
    // A3: the offsets to the target in the vehicle's frame, above the target on the same per-eye ray geometry
    label.position.copy(off).add(new THREE.Vector3(0, -0.045 * dist, 0));
    label.userData.base = label.position.clone(); // keepLabelsInView() shifts it from here when it would be cut
    label.scale.set(0.24 * dist, 0.045 * dist, 1);
    if (label.visible) drawLabel(label, fs.xyz_m);
  }
  gridPlane.visible = aug === "A2";
  if (aug === "A2") drawGrid(fs.grid, fs.active, reachedSet);
  $("targets").textContent = state.task.live ? (fs.xyz_m ? `nearest ${Math.hypot(...fs.xyz_m).toFixed(1)} m` : "none in path")
    : `${fs.reached} / ${state.task.targets}`;
  state.dirty = true;
}

// -- head pose and eyes -------------------------------------------------------------------------------------------
function headMatrix(v) {
  // home orientation (OpenCV axes: x right, y down, z forward) turned by the mouse-look yaw (about y) and pitch (x)
  return v.base.clone().multiply(new THREE.Matrix4().makeRotationY(state.yaw)).multiply(new THREE.Matrix4().makeRotationX(state.pitch));
}

function placeEyes(v, eyePositions) {
  for (const eye of ["left", "right"]) {
    const g = v[eye].group, p = eyePositions[eye];
    g.matrix.copy(v[eye].worldFromSphereRot).setPosition(p); // the sphere follows the eye, keeps its camera's turn
    g.matrixWorldNeedsUpdate = true;
  }
}

// The preview's field of view for an eye of aspect ``aspect``: the camera's, widened where needed so that the whole
// image (and so every AR element on it) is inside the eye's view
function eyeVfov(v, aspect) {
  const vf = Math.max(v.vfov, v.vfovImage);
  if (!v.hfov) return vf;
  const need = 2 * Math.atan(Math.tan((v.hfov * Math.PI) / 360) / aspect) * 180 / Math.PI;
  return Math.max(vf, need);
}

// Each eye's A3 label, moved (if it would be cut at that eye's edge) by the same shift in both eyes, so its
// disparity, and so the depth it fuses at, stays; the A2 map placed in the eyes' common view
function keepLabelsInView(v) {
  const MARGIN = 0.02; // NDC
  const boxes = [];
  scene.updateMatrixWorld();
  for (const eye of ["left", "right"]) {
    const label = v[eye].label;
    if (!label.visible || !label.userData.base) continue;
    label.position.copy(label.userData.base);
    label.updateMatrixWorld(true);
    const cam = cams[eye];
    cam.updateMatrixWorld(true);
    const p = new THREE.Vector3().setFromMatrixPosition(label.matrixWorld).applyMatrix4(cam.matrixWorldInverse);
    const z = -p.z;
    if (!(z > 0)) continue;
    const tanV = Math.tan((cam.fov * Math.PI) / 360), tanH = tanV * cam.aspect;
    const ndc = [p.x / (z * tanH), p.y / (z * tanV)];
    const half = [label.scale.x / 2 / (z * tanH), label.scale.y / 2 / (z * tanV)];
    boxes.push({ eye, label, z, tanH, tanV, ndc, half, cam });
  }
  if (!boxes.length) return;
  const shift = [0, 0];
  for (const k of [0, 1]) {
    const lo = Math.min(...boxes.map((b) => b.ndc[k] - b.half[k])), hi = Math.max(...boxes.map((b) => b.ndc[k] + b.half[k]));
    if (hi - lo > 2 - 2 * MARGIN) shift[k] = -(lo + hi) / 2; // wider than the view: centred
    else if (lo < -1 + MARGIN) shift[k] = -1 + MARGIN - lo;
    else if (hi > 1 - MARGIN) shift[k] = 1 - MARGIN - hi;
  }
  if (!shift[0] && !shift[1]) return;
  for (const b of boxes) {
    // the shift in the eye's camera axes at the label's depth, taken into the label's parent (the eye's sphere)
    const x = new THREE.Vector3().setFromMatrixColumn(b.cam.matrixWorld, 0), y = new THREE.Vector3().setFromMatrixColumn(b.cam.matrixWorld, 1);
    const world = new THREE.Vector3().setFromMatrixPosition(b.label.matrixWorld)
      .addScaledVector(x, shift[0] * b.z * b.tanH).addScaledVector(y, shift[1] * b.z * b.tanV);
    b.label.parent.updateMatrixWorld(true);
    b.label.position.copy(b.label.parent.worldToLocal(world));
  }
}

function placeHud(cam) {
  // the A2 map 1.2 m ahead, in the lower left of the view, whatever the eye's field of view
  const d = 1.2, tanV = Math.tan((cam.fov * Math.PI) / 360), tanH = tanV * cam.aspect;
  const size = Math.min(0.32, 0.45 * d * tanV * 2, 0.45 * d * tanH * 2);
  gridPlane.scale.setScalar(size / 0.32);
  gridPlane.position.set(-d * tanH * 0.96 + size / 2, -d * tanV * 0.96 + size / 2, -d);
}

function previewEyes(v) {
  const head = headMatrix(v);
  const x = new THREE.Vector3().setFromMatrixColumn(head, 0);
  const pos = {
    left: v.centre.clone().addScaledVector(x, -v.baseline / 2),
    right: v.centre.clone().addScaledVector(x, v.baseline / 2),
  };
  placeEyes(v, pos);
  for (const eye of ["left", "right"]) {
    const m = head.clone().multiply(FLIP).setPosition(pos[eye]);
    cams[eye].matrix.copy(m);
    cams[eye].matrixWorldNeedsUpdate = true;
  }
  hud.matrix.copy(head.clone().multiply(FLIP).setPosition(v.centre));
  hud.matrixWorldNeedsUpdate = true;
}

// -- preview rendering --------------------------------------------------------------------------------------------
let rtL = null, rtR = null;
const anaglyph = new THREE.Mesh(new THREE.PlaneGeometry(2, 2), new THREE.ShaderMaterial({
  uniforms: { tL: { value: null }, tR: { value: null } },
  vertexShader: "varying vec2 vUv; void main() { vUv = uv; gl_Position = vec4(position.xy, 0.0, 1.0); }",
  fragmentShader: "uniform sampler2D tL; uniform sampler2D tR; varying vec2 vUv;\n" +
    "void main() { vec3 l = texture2D(tL, vUv).rgb; vec3 r = texture2D(tR, vUv).rgb;\n" +
    "  gl_FragColor = vec4(l.r, r.g, r.b, 1.0);\n  #include <colorspace_fragment>\n}",
  depthTest: false, depthWrite: false,
}));
const quadScene = new THREE.Scene(); quadScene.add(anaglyph);
const quadCam = new THREE.OrthographicCamera(-1, 1, 1, -1, 0, 1);

function resize() {
  // CSS pixels (three.js scales viewports by the pixel ratio); the drawing buffer is RENDER_SCALE times that
  const w = canvas.clientWidth, h = canvas.clientHeight;
  if (canvas.width !== Math.floor(w * RENDER_SCALE) || canvas.height !== Math.floor(h * RENDER_SCALE)) renderer.setSize(w, h, false);
  return [w, h];
}

// Without WebGL: the side-by-side stereo frame as it arrives (no spheres, head motion or A2/A3), the A1 target
// marked at its pixel in each eye's image (the frame state's anchors)
function renderFlat() {
  const w = canvas.clientWidth, h = canvas.clientHeight, bw = Math.floor(w * RENDER_SCALE), bh = Math.floor(h * RENDER_SCALE);
  if (canvas.width !== bw || canvas.height !== bh) { canvas.width = bw; canvas.height = bh; }
  flat.fillStyle = "#000"; flat.fillRect(0, 0, bw, bh);
  const src = state.video && state.video.canvas;
  if (!src) return;
  const k = Math.min(bw / src.width, bh / src.height), dw = src.width * k, dh = src.height * k;
  const x0 = (bw - dw) / 2, y0 = (bh - dh) / 2;
  flat.drawImage(src, x0, y0, dw, dh);
  const fs = state.shown;
  if (!fs || !fs.anchors || state.augmentation !== "A1") return;
  flat.strokeStyle = "#ff00ff"; flat.lineWidth = Math.max(2, 3 * k);
  ["left", "right"].forEach((eye, i) => {
    const a = fs.anchors[eye];
    if (!a) return;
    const [u, vv] = a.pixel; // pixel (0, 0) = centre of the top-left pixel of that eye's image
    flat.beginPath();
    flat.arc(x0 + (i * src.width / 2 + u + 0.5) * k, y0 + (vv + 0.5) * k, 8 * k, 0, 2 * Math.PI);
    flat.stroke();
  });
}

function renderPreview() {
  if (!renderer) { renderFlat(); return; }
  const v = views[state.shown ? state.shown.viewpoint : state.viewpoint];
  if (!v) return;
  const [w, h] = resize();
  previewEyes(v);
  renderer.setClearColor(0x000000, 1);
  if (state.mode === "sbs") {
    const hw = Math.floor(w / 2);
    renderer.setScissorTest(true);
    renderer.setRenderTarget(null);
    renderer.setScissor(0, 0, w, h); renderer.setViewport(0, 0, w, h); renderer.clear();
    for (const eye of ["left", "right"]) { cams[eye].aspect = hw / h; cams[eye].fov = eyeVfov(v, hw / h); cams[eye].updateProjectionMatrix(); }
    placeHud(cams.left); keepLabelsInView(v);
    for (const [eye, x0] of [["left", 0], ["right", hw]]) {
      renderer.setScissor(x0, 0, hw, h); renderer.setViewport(x0, 0, hw, h);
      renderer.render(scene, cams[eye]);
    }
    renderer.setScissorTest(false);
  } else {
    const bw = canvas.width, bh = canvas.height;
    if (!rtL || rtL.width !== bw || rtL.height !== bh) {
      for (const rt of [rtL, rtR]) if (rt) rt.dispose();
      rtL = new THREE.WebGLRenderTarget(bw, bh, { depthBuffer: false });
      rtR = new THREE.WebGLRenderTarget(bw, bh, { depthBuffer: false });
    }
    for (const eye of ["left", "right"]) { cams[eye].aspect = w / h; cams[eye].fov = eyeVfov(v, w / h); cams[eye].updateProjectionMatrix(); }
    placeHud(cams.left); keepLabelsInView(v);
    for (const [eye, rt] of [["left", rtL], ["right", rtR]]) {
      renderer.setRenderTarget(rt); renderer.clear(); renderer.render(scene, cams[eye]); // viewport: the target's
    }
    renderer.setRenderTarget(null); renderer.setViewport(0, 0, w, h); renderer.clear();
    anaglyph.material.uniforms.tL.value = rtL.texture; anaglyph.material.uniforms.tR.value = rtR.texture;
    renderer.render(quadScene, quadCam);
  }
}

// -- XR -----------------------------------------------------------------------------------------------------------
async function checkXR() {
  if (!renderer) {
    const firefox = /Firefox\//.test(navigator.userAgent);
    $("xr-status").textContent = `WebGL unavailable (${glError || "no context"}): showing the stereo video flat, without the spheres, head motion or A2/A3` +
      (firefox ? "; headless Firefox on Linux has no GL driver, a desktop Firefox with a GPU (or Mesa) draws the full preview" : "");
    console.warn($("xr-status").textContent);
    return;
  }
  try { state.xrSupported = !!(navigator.xr && await navigator.xr.isSessionSupported("immersive-vr")); } catch { state.xrSupported = false; }
  if (state.xrSupported) { $("enter-vr").hidden = false; $("xr-status").textContent = "XR headset available"; }
  else $("xr-status").textContent = "No XR device found: showing the desktop preview (side by side or anaglyph; drag to look)";
}

async function enterXR() {
  const session = await navigator.xr.requestSession("immersive-vr", { optionalFeatures: ["local-floor"] });
  renderer.xr.enabled = true;
  renderer.xr.setReferenceSpaceType("local");
  await renderer.xr.setSession(session);
  state.xr = true;
  const v = views[state.viewpoint];
  // the arena placed so that the headset's start pose (identity, three.js axes) is the cameras' home pose
  const home = headMatrix(v).multiply(FLIP).setPosition(v.centre);
  world.matrix.copy(home.clone().invert()); world.matrixWorldNeedsUpdate = true;
  session.addEventListener("end", () => { state.xr = false; renderer.xr.enabled = false; world.matrix.identity(); world.matrixWorldNeedsUpdate = true; state.dirty = true; });
}

function xrEyes() {
  const v = views[state.shown ? state.shown.viewpoint : state.viewpoint];
  if (!v) return;
  const xrCam = renderer.xr.getCamera();
  const toWorld = world.matrix.clone().invert();
  const pos = {};
  ["left", "right"].forEach((eye, i) => {
    const c = xrCam.cameras[i] || xrCam;
    pos[eye] = new THREE.Vector3().setFromMatrixPosition(c.matrixWorld).applyMatrix4(toWorld);
  });
  placeEyes(v, pos);
  hud.matrix.copy(xrCam.matrixWorld).premultiply(toWorld); hud.matrixWorldNeedsUpdate = true;
}

// -- video --------------------------------------------------------------------------------------------------------
function makeDecoder() {
  const v = state.video;
  const dec = new VideoDecoder({
    output: (frame) => {
      const tr = traceOf(frame.timestamp);
      tr.decoded = nowServerMs();
      push(state.decoded, tr.decoded - frame.timestamp / 1000);
      // each decoded frame waits for its own display frame: two decoded between display frames are both shown
      // (one display frame apart) instead of the first being drawn over; more than FRAME_QUEUE waiting (a page far
      // behind) drops the oldest
      state.frameQueue.push(frame);
      while (state.frameQueue.length > FRAME_QUEUE) { state.frameQueue.shift().close(); state.dropped++; }
    },
    // a failed decoder is closed and a new one made at the next key frame (onChunk), never in a loop; a browser
    // that cannot decode the codec at all is caught by checkCodec() and told on screen
    error: (err) => { state.errors++; v.haveKey = false; v.decoder = null; console.warn("decoder", err); },
  });
  dec.configure({ codec: state.codec, optimizeForLatency: true });
  return dec;
}

function onChunk(buf) {
  const c = readChunk(buf);
  clock.onChunk(c);
  if (c.stream !== state.stereoIndex) return;
  const v = state.video;
  const { key, captureUs } = c;
  const tr = traceOf(captureUs);
  tr.arrived = nowServerMs();
  tr.sent = c.sentMs;
  push(state.arrival, tr.arrived - captureUs / 1000);
  if (!key && !v.haveKey) return;
  if (!v.decoder) {
    if (state.unsupported) return;
    v.decoder = makeDecoder();
  }
  if (key) v.haveKey = true;
  if (v.decoder.state !== "configured") return;
  if (v.decoder.decodeQueueSize > 8 && !key) { v.haveKey = false; state.skipped++; return; } // far behind: resume at a key frame
  v.decoder.decode(new EncodedVideoChunk({ type: key ? "key" : "delta", timestamp: captureUs, data: c.data }));
}

// decoded frames waiting for a display frame, at most FRAME_QUEUE (each waits at most a display frame per one ahead)
const FRAME_QUEUE = 3;

// one decoded frame into the video texture, with the frame state (AR, vehicle) captured with it
function showDecoded(frame) {
  const v = state.video;
  const tr = traceOf(frame.timestamp);
  v.ctx.drawImage(frame, 0, 0, v.canvas.width, v.canvas.height);
  v.tex.needsUpdate = true;
  state.dirty = true;
  tr.drawn = nowServerMs();
  const fs = state.frameStates.get(frame.timestamp);
  const ts = frame.timestamp;
  frame.close();
  if (fs) { state.shown = fs; applyFrameState(fs); }
  state.toMeasure = { ts, fs };
}

// -- the frame loop -----------------------------------------------------------------------------------------------
function frame() {
  const t0 = performance.now();
  state.displayFrames++;
  if (state.lastRaf !== null) push(state.frameMs, t0 - state.lastRaf);
  state.lastRaf = t0;
  // the display frame after the one that drew: by now the compositor has taken the drawing (a conservative
  // "on screen" time; the readouts use the end of the drawing frame, as they always have)
  const last = state.lastDrawn;
  if (last) {
    state.lastDrawn = null;
    const tr = state.trace.get(last.ts);
    if (tr) tr.nextFrame = clock.at(t0);
    if (last.inputT !== null) push(state.controlLatencyNextFrame, t0 - last.inputT);
  }
  pollGamepad();
  const [w, h] = [canvas.clientWidth, canvas.clientHeight];
  if (w !== state.cssSize?.[0] || h !== state.cssSize?.[1]) { state.cssSize = [w, h]; state.dirty = true; }
  if (state.frameQueue.length) showDecoded(state.frameQueue.shift());
  const draw = state.xr || RENDER_ALWAYS || state.dirty;
  if (draw) {
    state.dirty = false;
    if (state.xr) { xrEyes(); renderer.render(scene, cams.left); } else renderPreview();
    state.rendered++;
    push(state.renderMs, performance.now() - t0);
  }
  const m = draw ? state.toMeasure : null;
  if (m) {
    state.toMeasure = null;
    state.presented++;
    push(state.presentTimes, performance.now(), 50);
    const tr = state.trace.get(m.ts);
    if (tr) { tr.raf = clock.at(t0); tr.presented = nowServerMs(); }
    // the frame state's t_ns is the exact capture time (the header's carries the engine's one-off clock offset)
    push(state.videoLatency, nowServerMs() - (m.fs ? m.fs.t_ns / 1e6 : m.ts / 1000));
    const p = state.pendingInput;
    state.lastDrawn = { ts: m.ts, inputT: null };
    if (p && m.fs && m.fs.applied_seq >= p.seq && moved(m.fs.vehicle, p.vehicle)) {
      state.lastDrawn.inputT = p.t;
      push(state.controlLatency, performance.now() - p.t);
      // where it went: input -> capture of the first frame showing it (server clock), capture -> this screen
      const inputServerMs = clock.at(p.t);
      push(state.controlSplit, [m.fs.t_ns / 1e6 - inputServerMs, nowServerMs() - m.fs.t_ns / 1e6]);
      state.pendingInput = null;
    }
    canvas.dataset.presented = String(state.presented);
    if (m.fs) send({ type: "presented", frame_id: m.fs.frame_id }); // flow control: the server renders on
  }
}

function moved(a, b) {
  if (!a || !b) return false;
  return Math.hypot(a.x_m - b.x_m, a.y_m - b.y_m) > 1e-4 || Math.abs(a.heading_rad - b.heading_rad) > 1e-4;
}

// -- control ------------------------------------------------------------------------------------------------------
const keys = new Set();
const DRIVE_KEYS = { w: [1, 0], arrowup: [1, 0], s: [-1, 0], arrowdown: [-1, 0], a: [0, 1], arrowleft: [0, 1], d: [0, -1], arrowright: [0, -1] };
function keyCommand() {
  let t = 0, s = 0;
  for (const k of keys) { const d = DRIVE_KEYS[k]; if (d) { t += d[0]; s += d[1]; } }
  return [Math.max(-1, Math.min(1, t)), Math.max(-1, Math.min(1, s))];
}
let gamepadCommand = [0, 0];
// Stick -> [throttle, steer]: forward and left positive, a dead zone of 0.12. In a WebXR session the controllers'
// thumbsticks (xr-standard mapping: axes 2 and 3; a headset's controllers are not in navigator.getGamepads()),
// otherwise the first connected Gamepad API pad's left stick (standard mapping: axes 0 and 1).
function stickCommand() {
  const dz = (x) => (Math.abs(x) < 0.12 ? 0 : Math.max(-1, Math.min(1, x)));
  const session = state.xr ? renderer.xr.getSession() : null;
  if (session) {
    for (const src of session.inputSources) {
      const g = src.gamepad;
      if (!g || g.mapping !== "xr-standard" || g.axes.length < 4) continue;
      const cmd = [dz(-g.axes[3]), dz(-g.axes[2])];
      if (cmd[0] || cmd[1]) return cmd;
    }
  }
  const pads = navigator.getGamepads ? navigator.getGamepads() : [];
  const pad = [...pads].find((p) => p && p.connected && p.mapping !== "xr-standard");
  if (!pad) return [0, 0];
  return [dz(-(pad.axes[1] || 0)), dz(-(pad.axes[0] || 0))];
}
function pollGamepad() {
  const cmd = stickCommand();
  if (cmd[0] !== gamepadCommand[0] || cmd[1] !== gamepadCommand[1]) { gamepadCommand = cmd; sendDrive(); }
}
function sendDrive() {
  const k = keyCommand();
  const cmd = k[0] || k[1] ? k : gamepadCommand;
  const wasStill = state.command[0] === 0 && state.command[1] === 0;
  state.command = cmd;
  state.seq++;
  if (wasStill && (cmd[0] || cmd[1]) && !state.pendingInput) {
    state.pendingInput = { seq: state.seq, t: performance.now(), vehicle: state.shown ? state.shown.vehicle : null };
  }
  if (inControl() && !(state.task && state.task.live)) send({ type: "drive", seq: state.seq, throttle: cmd[0], steer: cmd[1] });
}
// One page at a time is in control (the server decides); the others watch and may take over.
function inControl() { return !!state.control && state.control.you; }  // nothing is sent before the hello
function showControl(c) {
  state.control = c;
  $("control").hidden = c.you;
  $("control-text").textContent = c.you ? "" : c.taken ? "Another page took control; this page is watching."
    : c.held ? "Another page is in control; this page is watching." : "Nobody is in control.";
  $("viewpoint").disabled = !c.you || !!(state.task && state.task.live);
  $("augmentation").disabled = !c.you;
  if (c.you) { state.seq = 0; setViewpoint(state.viewpoint); setAugmentation(state.augmentation); }
}
$("take-control").addEventListener("click", () => send({ type: "take_control" }));
window.addEventListener("keydown", (e) => {
  const k = e.key.toLowerCase();
  if (!(k in DRIVE_KEYS) || e.target.tagName === "SELECT") return;
  e.preventDefault();
  if (keys.has(k)) return;
  keys.add(k); sendDrive();
});
window.addEventListener("keyup", (e) => { const k = e.key.toLowerCase(); if (keys.delete(k)) sendDrive(); });
window.addEventListener("blur", () => { keys.clear(); sendDrive(); });

let drag = null;
canvas.addEventListener("pointerdown", (e) => { drag = [e.clientX, e.clientY]; canvas.setPointerCapture(e.pointerId); });
canvas.addEventListener("pointerup", () => { drag = null; });
canvas.addEventListener("pointermove", (e) => {
  if (!drag) return;
  state.yaw = Math.max(-1.4, Math.min(1.4, state.yaw + (e.clientX - drag[0]) * 0.004));
  state.pitch = Math.max(-1.0, Math.min(1.0, state.pitch - (e.clientY - drag[1]) * 0.004));
  state.dirty = true; // head motion: drawn at the next display frame
  drag = [e.clientX, e.clientY];
});

function send(obj) { if (state.ws && state.ws.readyState === WebSocket.OPEN) state.ws.send(JSON.stringify(obj)); }
function ping() { send(clock.ping()); }

function setViewpoint(name) {
  state.viewpoint = name; $("viewpoint").value = name;
  if (inControl() && !(state.task && state.task.live)) send({ type: "viewpoint", name });
}
function setAugmentation(name) { state.augmentation = name; $("augmentation").value = name; if (inControl()) send({ type: "augmentation", name }); if (state.shown) applyFrameState(state.shown); }
function setMode(name) { state.mode = name; $("mode").value = name; state.dirty = true; }
$("viewpoint").addEventListener("change", (e) => { setViewpoint(e.target.value); e.target.blur(); });
$("augmentation").addEventListener("change", (e) => { setAugmentation(e.target.value); e.target.blur(); });
$("mode").addEventListener("change", (e) => { setMode(e.target.value); e.target.blur(); });
$("enter-vr").addEventListener("click", () => enterXR().catch((err) => { $("xr-status").textContent = `XR failed: ${err}`; }));

// stereo frames presented per second (each draws both eyes), over the last 50
function videoFps() {
  const p = state.presentTimes;
  return p.length > 2 ? (p.length - 1) * 1000 / (p[p.length - 1] - p[0]) : null;
}

function refreshReadouts() {
  const f = (x, d = 1) => (x === null ? "–" : x.toFixed(d));
  $("video-latency").textContent = f(median(state.videoLatency));
  $("control-latency").textContent = f(median(state.controlLatency));
  $("frame-ms").textContent = f(median(state.frameMs));
  $("render-ms").textContent = f(median(state.renderMs), 2);
  const fps = videoFps();
  $("video-fps").textContent = fps === null ? "–" : fps.toFixed(1);
  $("rejected").textContent = String(state.rejected);
  const ok = (a) => a.slice(-100).filter((x) => Number.isFinite(x) && x >= 0);
  send({ type: "report", control_latency_ms: ok(state.controlLatency), frame_ms: ok(state.frameMs), video_latency_ms: ok(state.videoLatency) });
}

function connect() {
  if (typeof VideoDecoder === "undefined") {
    $("status").textContent = "this browser lacks WebCodecs (use current Chromium, over http://127.0.0.1 or https)";
    $("status").className = "status down";
    return;
  }
  const ws = new WebSocket(socketUrl());
  ws.binaryType = "arraybuffer";
  state.ws = ws;
  ws.onopen = () => { if (!state.unsupported) { $("status").textContent = "live"; $("status").className = "status live"; } ping(); };
  ws.onclose = () => { if (!state.unsupported) $("status").textContent = "disconnected: retrying"; $("status").className = "status down"; setTimeout(connect, 1000); };
  state.rxBytes = 0;
  ws.onmessage = (ev) => {
    if (typeof ev.data !== "string") { state.rxBytes += ev.data.byteLength; onChunk(ev.data); ack(false); return; }
    const msg = JSON.parse(ev.data);
    if (msg.type === "hello") { onHello(msg); if (msg.study) showStudy(msg.study); }
    else if (msg.type === "control") showControl(msg);
    else if (msg.type === "study_step") showStudy(msg);
    else if (msg.type === "frame") {
      state.frameStates.set(msg.capture_us, msg);
      if (state.frameStates.size > 120) state.frameStates.delete(state.frameStates.keys().next().value);
    } else if (msg.type === "pong") {
      clock.onPong(msg);
    } else if (msg.type === "error") { state.rejected++; console.warn("server rejected a control message:", msg.message); }
    else if (msg.type === "stats" && msg.client) {
      state.flow = msg.client;
      if (!state.unsupported && state.ws && state.ws.readyState === WebSocket.OPEN) {
        $("status").textContent = msg.client.degraded ? `live, degraded: skipping to key frames (${msg.client.skipped} skipped)` : "live";
        $("status").className = "status " + (msg.client.degraded ? "degraded" : "live");
      }
    }
  };
}

// WebCodecs without this codec (Firefox on Linux decodes H.264 only through the system's FFmpeg, libavcodec): say so
// on screen instead of a blank view, and stop making decoders
async function checkCodec(codec) {
  const ok = await codecSupported(codec);
  if (ok || codec !== state.codec) return;
  state.unsupported = unsupportedText(codec);
  const v = state.video;
  if (v && v.decoder && v.decoder.state !== "closed") v.decoder.close();
  if (v) v.decoder = null;
  $("status").textContent = state.unsupported;
  $("status").className = "status down";
  console.warn(state.unsupported);
}

function onHello(msg) {
  state.hello = msg; state.codec = msg.codec; state.task = msg.task;
  checkCodec(msg.codec);
  if (msg.task.live) {
    // a live rig: its one stereo pair, nothing to drive
    const sel = $("viewpoint");
    sel.innerHTML = "";
    const o = document.createElement("option"); o.value = msg.task.viewpoint; o.textContent = `${msg.task.pair.join(" / ")} (${msg.task.source})`;
    sel.appendChild(o);
    state.viewpoint = msg.task.viewpoint;
    $("hint").textContent = "look: drag the view · AR: the nearest obstacle in the machine's path, from the live lidar depth";
  }
  if (!Object.keys(views).length) {
    const vp0 = Object.values(msg.task.viewpoints)[0];
    state.video = { ...eyeTexture("stereo", 2 * vp0.width, vp0.height), haveKey: false };
    state.video.decoder = state.unsupported ? null : makeDecoder();
    buildViews(msg.task);
  }
  state.video.haveKey = false;
  state.stereoIndex = msg.streams.findIndex((s) => s.name === "stereo");
  showControl(msg.control || { you: true, held: true }); // in control: tell the server what this page shows
}

// -- study mode (teleview qoe run): attempts and questionnaires, driven by the server's steps -----------------------
function showStudy(step) {
  const box = $("study");
  state.study = step;
  if (!step) { box.hidden = true; return; }
  for (const id of ["viewpoint", "augmentation"]) $(id).disabled = true; // the plan decides
  const esc = (t) => String(t).replace(/[&<>"]/g, (c) => ({ "&": "&amp;", "<": "&lt;", ">": "&gt;", '"': "&quot;" })[c]);
  if (step.kind === "attempt") {
    setViewpoint(step.levels.viewpoint);
    setAugmentation(step.levels.augmentation);
    if (step.running) { box.hidden = true; return; }
    box.innerHTML = `<h2>Trial ${step.trial} (${esc(step.phase)})</h2>
      <p>Viewpoint <b>${esc(step.levels.viewpoint)}</b>, augmentation <b>${esc(step.levels.augmentation)}</b>.</p>
      <p>Drive to the orange target and touch it with the front of the vehicle; the next one lights up. The attempt
      ends when every target is reached or after ${Math.round(step.limit_s)} s.</p>
      <button id="study-start">Start</button> <button id="study-end">Give up this attempt</button>`;
    $("study-start").onclick = () => send({ type: "study", action: "start" });
    $("study-end").onclick = () => send({ type: "study", action: "end" });
    box.hidden = false;
  } else if (step.kind === "ratings" || step.kind === "ssq") {
    const title = step.kind === "ssq" ? `Symptoms (${esc(step.phase)}): how much is each affecting you right now?` : `Trial ${step.trial}: your ratings`;
    const groups = step.questions.map((q) => {
      const opts = [];
      for (let v = q.low; v <= q.high; v++) {
        const anchor = q.anchors.length ? q.anchors[v - q.low] : String(v);
        opts.push(`<label><input type="radio" name="${esc(q.name)}" value="${v}"> ${v} ${esc(anchor)}</label>`);
      }
      return `<fieldset data-q="${esc(q.name)}"><legend>${esc(q.text)}</legend>${opts.join("")}</fieldset>`;
    });
    box.innerHTML = `<h2>${title}</h2><form id="study-form">${groups.join("")}<button type="submit">Continue</button> <span id="study-missing" class="note"></span></form>`;
    $("study-form").onsubmit = (e) => {
      e.preventDefault();
      const values = {}, missing = [];
      for (const q of step.questions) {
        const checked = box.querySelector(`input[name="${CSS.escape(q.name)}"]:checked`);
        if (checked) values[q.name] = Number(checked.value); else missing.push(q.text);
      }
      if (missing.length) { $("study-missing").textContent = `please answer: ${missing.join("; ")}`; return; }
      send({ type: "answers", kind: step.kind, values });
    };
    box.hidden = false;
  } else {
    box.innerHTML = `<h2>Session complete</h2><p>${step.rows_written} observations written. Thank you.</p>`;
    box.hidden = false;
  }
}

// for tests and the curious: window.immersive.summary()
window.immersive = {
  state, setViewpoint, setAugmentation, setMode,
  summary: () => ({
    presented: state.presented, rendered: state.rendered, display_frames: state.displayFrames, errors: state.errors, skipped: state.skipped, dropped: state.dropped, rejected: state.rejected, viewpoint: state.shown && state.shown.viewpoint,
    augmentation: state.augmentation, mode: state.mode, xr_supported: state.xrSupported, webgl: !!renderer, webgl_error: glError, unsupported: state.unsupported,
    anchors: state.shown && state.shown.anchors, xyz_m: state.shown && state.shown.xyz_m, live: !!(state.task && state.task.live),
    eye_vfov_deg: cams.left.fov, eye_aspect: cams.left.aspect, video_fps: videoFps(), video_latency_ms: median(state.videoLatency),
    control_latency_ms: [...state.controlLatency], frame_ms: median(state.frameMs), render_ms: median(state.renderMs),
    arrival_ms: median(state.arrival), decoded_ms: median(state.decoded), canvas: [canvas.width, canvas.height], vehicle: state.shown && state.shown.vehicle, study: state.study,
    control: state.control,
  }),
  takeControl: () => send({ type: "take_control" }),
};

checkXR();
connect();
// window rAF in the preview, the XR session's frame loop in a headset
if (renderer) renderer.setAnimationLoop(frame);
else { const loop = () => { frame(); requestAnimationFrame(loop); }; requestAnimationFrame(loop); }
setInterval(refreshReadouts, 1000);
setInterval(ping, 2000);
setInterval(() => ack(true), 100);
setInterval(sendDrive, 50); // the held command, 20 times a second: the server's dead-man stops the vehicle without it
