// The BTF viewer page: loads the BTFs' factors, the mesh and the environment from the server,
// keeps one camera and one light for all BTFs, and shows a picked texel's ABRDF (docs/viewer.md).
import { Renderer, unpack } from "/static/viewer-gl.js";

const $ = (id) => document.getElementById(id);
const params = new URLSearchParams(location.search);

const state = {
  shape: params.get("shape") || "sphere",
  // btfscan.render defaults: Camera(-90°, 35°, 160 mm, 30°), PointLight.orbit(-45°, 50°, 200 mm)
  camera: { azimuth: -90, elevation: 35, distance: 160, fov: 30, target: [0, 0, 0] },
  light: { kind: params.get("light") || "point", azimuth: -45, elevation: 50, distance: 200, irradiance: 1,
           env: params.get("env") || "studio" },
  exposure: 1,
};

const viewer = { ready: false, firstFrameMs: null, state, info: null, texel: null, frames: 0, timings: {} };
window.viewer = viewer;

let renderer, info, srgb;
let pending = false;

function redraw() {
  if (pending) return;
  pending = true;
  requestAnimationFrame(() => { pending = false; drawNow(); });
}

function drawNow() {
  renderer.draw(state);
  viewer.frames++;
  const l = state.light, c = state.camera;
  $("readout").textContent = `light ${l.kind}: azimuth ${l.azimuth.toFixed(0)}°, elevation ${l.elevation.toFixed(0)}°` +
    ` · camera ${c.azimuth.toFixed(0)}°/${c.elevation.toFixed(0)}° at ${c.distance.toFixed(1)} mm`;
}

async function loadMesh(shape) {
  renderer.setMesh(await unpack(await fetch(`/api/mesh/${shape}`)));
  state.shape = shape;
}

async function loadEnv(name) {
  for (let i = 0; i < info.btfs.length; i++) {
    if (!renderer.envs[`${i}/${name}`]) renderer.setEnvironment(i, name, await unpack(await fetch(`/api/env/${name}?btf=${i}`)));
  }
}

// the distance below which the camera would enter the shape (zoom down to texel level, not inside)
function minDistance() {
  const c = state.camera, rad = Math.PI / 180;
  const d = [Math.cos(c.elevation * rad) * Math.cos(c.azimuth * rad), Math.cos(c.elevation * rad) * Math.sin(c.azimuth * rad),
             Math.sin(c.elevation * rad)];
  const v = renderer.mesh.vertices;
  let m = 0;
  for (let i = 0; i < v.length; i += 11) m = Math.max(m, v[i] * d[0] + v[i + 1] * d[1] + v[i + 2] * d[2]);
  return m + 0.3;
}

function clampCamera() {
  const c = state.camera;
  c.elevation = Math.max(-89, Math.min(89, c.elevation));
  c.distance = Math.max(minDistance(), Math.min(2000, c.distance));
  c.near = Math.max(1e-3, (c.distance - minDistance() + 0.3) * 0.2);
}

function encode(x) {
  const n = srgb.length - 1, f = Math.max(0, Math.min(1, x)) * n, i = Math.floor(f), j = Math.min(i + 1, n);
  return srgb[i] + (srgb[j] - srgb[i]) * (f - i);
}

function nearestDir(dirs, t, p) {
  const rad = Math.PI / 180;
  const u = [Math.sin(t * rad) * Math.cos(p * rad), Math.sin(t * rad) * Math.sin(p * rad), Math.cos(t * rad)];
  let best = -2, bi = 0;
  dirs.forEach(([tt, pp], i) => {
    const d = Math.sin(tt * rad) * Math.cos(pp * rad) * u[0] + Math.sin(tt * rad) * Math.sin(pp * rad) * u[1] + Math.cos(tt * rad) * u[2];
    if (d > best) { best = d; bi = i; }
  });
  return bi;
}

// the ABRDF as an image: column = light direction, row = view direction (their order in the store)
function drawAbrdf(t) {
  const nv = t.values.length, nl = t.values[0].length;
  const cv = $("abrdf"); cv.width = nl; cv.height = nv;
  const ctx = cv.getContext("2d"), img = ctx.createImageData(nl, nv);
  for (let v = 0; v < nv; v++) for (let l = 0; l < nl; l++) {
    const o = 4 * (v * nl + l), x = t.values[v][l];
    for (let c = 0; c < 3; c++) img.data[o + c] = Math.round(255 * encode(x[c] * state.exposure));
    img.data[o + 3] = 255;
  }
  ctx.putImageData(img, 0, 0);
  const b = info.btfs[viewer.texelBtf];
  $("texel-info").textContent = `${b.name}: texel row ${t.row}, column ${t.col} (${nl} lights × ${nv} views, from the store)`;
  const s = t.slice_samples;
  const sc = $("slices");
  if (!s) { sc.hidden = true; $("slice-info").textContent = b.slice_source ? "" : "The store names no slice set it came from."; return; }
  sc.hidden = false; sc.width = nl; sc.height = nv;
  const sctx = sc.getContext("2d"), simg = sctx.createImageData(nl, nv);
  s.directions.forEach((d, k) => {
    const l = nearestDir(t.light_dirs, d[0], d[1]), v = nearestDir(t.view_dirs, d[2], d[3]);
    const o = 4 * (v * nl + l);
    for (let c = 0; c < 3; c++) simg.data[o + c] = Math.round(255 * encode(s.values[k][c] * state.exposure));
    simg.data[o + 3] = 255;
  });
  sctx.putImageData(simg, 0, 0);
  $("slice-info").textContent = `${s.values.length} slice samples from ${s.path}, each at its nearest light × view cell`;
}

async function showTexel(hit) {
  const r = await fetch(`/api/btf/${hit.btf}/texel?row=${hit.row}&col=${hit.col}`);
  const t = await r.json();
  viewer.texelBtf = hit.btf;
  viewer.texel = t;
  drawAbrdf(t);
  return t;
}

// mouse: drag the light (left), orbit (right or shift), zoom (wheel); a click without a drag picks
function controls(canvas) {
  let drag = null;
  canvas.addEventListener("contextmenu", (e) => e.preventDefault());
  canvas.addEventListener("pointerdown", (e) => {
    drag = { x: e.clientX, y: e.clientY, orbit: e.button === 2 || e.shiftKey, moved: false };
    canvas.setPointerCapture(e.pointerId);
  });
  canvas.addEventListener("pointermove", (e) => {
    if (!drag) return;
    const dx = e.clientX - drag.x, dy = e.clientY - drag.y;
    if (Math.abs(dx) + Math.abs(dy) < 1) return;
    drag.moved = true; drag.x = e.clientX; drag.y = e.clientY;
    if (drag.orbit) {
      state.camera.azimuth -= dx * 0.4; state.camera.elevation += dy * 0.4; clampCamera();
    } else {
      state.light.azimuth -= dx * 0.5;
      state.light.elevation = Math.max(1, Math.min(90, state.light.elevation - dy * 0.3));
    }
    redraw();
  });
  canvas.addEventListener("pointerup", async (e) => {
    const d = drag; drag = null;
    if (d && !d.moved && !d.orbit) {
      const r = canvas.getBoundingClientRect();
      const hit = renderer.pick(state, e.clientX - r.left, e.clientY - r.top);
      if (hit) await showTexel(hit);
    }
  });
  canvas.addEventListener("wheel", (e) => {
    e.preventDefault();
    const m = minDistance(), c = state.camera;
    // zoom in steps of the distance to the surface, so it slows down near the texels
    c.distance = m + (c.distance - m) * Math.exp(e.deltaY * 0.002);
    clampCamera(); redraw();
  }, { passive: false });
}

async function main() {
  const t0 = performance.now();
  const mark = (what) => { viewer.timings[what] = Math.round(performance.now() - t0); };
  const canvas = $("view");
  const size = params.get("size");
  if (size) { const [w, h] = size.split("x").map(Number); canvas.width = w; canvas.height = h; }
  canvas.style.width = `${canvas.width}px`; canvas.style.height = `${canvas.height}px`;
  $("stage").style.width = `${canvas.width}px`;
  // the description first (the shader is sized by it), the rest fetched while the shader compiles
  const meshP = fetch(`/api/mesh/${state.shape}`).then(unpack);
  info = await fetch("/api/info").then((r) => r.json());
  viewer.info = info;
  mark("info");
  const texP = Promise.all(info.btfs.map((b, i) => fetch(`/api/btf/${i}/textures`).then(unpack)));
  renderer = new Renderer(canvas, { layers: Math.max(1, ...info.btfs.map((b) => b.layers)) });
  mark("shaders");
  srgb = info.srgb_lut;
  renderer.setSrgb(srgb);
  renderer.setMesh(await meshP);
  const texs = await texP;
  mark("mesh and textures fetched");
  info.btfs.forEach((b, i) => renderer.addBtf(b, texs[i]));
  mark("textures uploaded");
  // slice mode lights with point and directional lights only: an environment would cost every
  // sampled light direction times the map's weights a direction per pixel
  viewer.sliceMode = info.btfs.some((b) => b.source === "slices");
  if (viewer.sliceMode) {
    $("light").querySelector('option[value="environment"]').disabled = true;
    if (state.light.kind === "environment") state.light.kind = "point";
  }
  if (state.light.kind === "environment") await loadEnv(state.light.env);
  $("names").textContent = info.btfs.map((b) => `${b.name} (${b.height}×${b.width} texels, ${b.pixel_pitch_mm} mm)`).join("  |  ");
  $("approx").textContent = info.btfs.map((b) => b.source === "slices"
    ? `${b.name}: slice mode, rendered from its ${b.samples} slice samples with the ${b.method} reconstruction applied in the shader (${b.weights_per_direction.toFixed(0)} weights a direction on average)`
    : b.approximated
    ? `${b.name}: shown as a ${b.components[0]}-term approximation (${b.components[1]} + ${b.components[2]} chromatic), factorised on load${b.psnr_db ? `, PSNR ${b.psnr_db.toFixed(1)} dB` : ""}`
    : `${b.name}: factorised store, ${b.components.join(" + ")} terms`).join(" · ");
  for (const e of info.environments) $("env").add(new Option(e, e, e === state.light.env, e === state.light.env));
  $("shape").value = state.shape; $("light").value = state.light.kind;
  clampCamera();
  drawNow();
  renderer.gl.finish();
  mark("first frame");
  viewer.firstFrameMs = performance.now() - t0;   // from the script's start
  viewer.firstFrameAt = performance.now();        // from the navigation's start (performance.timeOrigin)
  viewer.ready = true;
  controls(canvas);
  $("shape").addEventListener("change", async (e) => { await loadMesh(e.target.value); clampCamera(); redraw(); });
  $("light").addEventListener("change", async (e) => {
    state.light.kind = e.target.value;
    if (state.light.kind === "environment") await loadEnv(state.light.env);
    redraw();
  });
  $("env").addEventListener("change", async (e) => { state.light.env = e.target.value; await loadEnv(e.target.value); redraw(); });
  $("exposure").addEventListener("input", (e) => {
    state.exposure = Math.pow(2, Number(e.target.value)); $("exposure-out").textContent = e.target.value;
    redraw(); if (viewer.texel) drawAbrdf(viewer.texel);
  });
}

// for scripts and tests: set part of the state and draw at once; read the canvas back
viewer.set = async (s) => {
  if (s.shape && s.shape !== state.shape) await loadMesh(s.shape);
  if (s.camera) Object.assign(state.camera, s.camera);
  if (s.light) Object.assign(state.light, s.light);
  if (viewer.sliceMode && state.light.kind === "environment") state.light.kind = "point";
  if (s.exposure !== undefined) state.exposure = s.exposure;
  if (state.light.kind === "environment") await loadEnv(state.light.env);
  drawNow();
  renderer.gl.finish();
  return true;
};
viewer.pixels = () => {
  const gl = renderer.gl, W = gl.drawingBufferWidth, H = gl.drawingBufferHeight;
  const out = new Uint8Array(4 * W * H);
  gl.readPixels(0, 0, W, H, gl.RGBA, gl.UNSIGNED_BYTE, out);
  const rows = [];
  for (let r = H - 1; r >= 0; r--) rows.push(Array.from(out.subarray(r * 4 * W, (r + 1) * 4 * W)));
  return { width: W, height: H, rgba: rows.flat() };
};
viewer.linear = () => {
  const a = renderer.linearPixels(state);
  return a ? { width: renderer.canvas.width, height: renderer.canvas.height, rgba: Array.from(a) } : null;
};
viewer.pick = (x, y) => {
  const hit = renderer.pick(state, x, y);
  return hit ? showTexel(hit).then((t) => ({ ...hit, values: t.values, slice_samples: t.slice_samples })) : null;
};

main().catch((e) => {
  viewer.error = String(e && e.stack || e);
  document.body.insertAdjacentHTML("afterbegin", `<pre class="error">${viewer.error}</pre>`);
  console.error(e);
});
