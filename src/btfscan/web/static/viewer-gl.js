// WebGL2 part of the BTF viewer: textures of the factorised BTF, the shaders, drawing and picking.
// The fragment shader mirrors btfscan.render (docs/rendering.md): 3 x 3 barycentric taps between
// the sampled light and view directions on the same triangulation, bilinear (mip-mapped) texels at
// the store's pixel pitch, wrapped as a tile; the BTF value is reconstructed from its factors.

export const MAX_LAYERS = 16;  // up to 64 components in all (four per texture layer)

const VERT = `#version 300 es
precision highp float;
layout(location = 0) in vec3 aPos;
layout(location = 1) in vec3 aNor;
layout(location = 2) in vec3 aTan;
layout(location = 3) in vec2 aUv;
uniform mat4 uViewProj;
out vec3 vPos; out vec3 vNor; out vec3 vTan; out vec2 vUv;
void main() {
  vPos = aPos; vNor = aNor; vTan = aTan; vUv = aUv;
  gl_Position = uViewProj * vec4(aPos, 1.0);
}`;

const FRAG = (maxg) => `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2DArray;
#define PI 3.141592653589793
#define MAXG ${maxg}
in vec3 vPos; in vec3 vNor; in vec3 vTan; in vec2 vUv;
uniform sampler2DArray uEigen;   // (layers, H, W) RGBA16F: four components a layer
uniform sampler2D uAbrdf;        // (V * G, L) RGBA16F: row v * G + g, column l
uniform sampler2D uLP, uLT, uLCS, uLCT, uVP, uVT, uVCS, uVCT;  // direction tables (R/RG/RGB 32F)
uniform float uLRmax, uVRmax;
uniform int uLGrid, uVGrid;
uniform int uLayers;
uniform ivec3 uK;
uniform mat3 uColour;            // columns: opponent axis c in RGB
uniform vec2 uTexSize;           // W, H texels
uniform float uPitch;            // mm per texel
uniform float uSeamMm;           // a quarter of the shape's size (mm)
uniform vec3 uCam;
uniform int uLightKind;          // 0 directional, 1 point, 2 environment
uniform vec3 uLightVec;
uniform vec3 uLightRgb;
uniform sampler2D uEnv;          // prefiltered lat-long map (RGBA32F)
uniform sampler2D uEnvDirs;      // (L, 1): local light vector xyz, weight w
uniform int uNLights;
uniform sampler2D uSrgb;         // (N, 1) R32F sRGB encoding of [0, 1]
uniform float uExposure;
uniform int uMode;               // 0 shade, 1 pick (texel row/column), 2 linear (float output)
uniform int uSource;             // 0 factors, 1 slice samples with the reconstruction's map
uniform sampler2DArray uSlices;  // (S, H, W) RGBA16F slice images
uniform sampler2D uRowPtr;       // (V * L + 1) row starts of the map, 64-wide R32F
uniform sampler2D uEntries;      // (nnz) (sample, weight), 1024-wide RG32F
out vec4 outColor;

int fetchI(sampler2D t, int i) { return int(texelFetch(t, ivec2(i % 64, i / 64), 0).r + 0.5); }

// btfscan.render lookup_local: barycentric taps of a local direction d (need not be unit)
bool lookupTaps(vec3 d, sampler2D P, sampler2D T, sampler2D CS, sampler2D CT, float rmax, int grid,
                bool fade, out ivec3 idx, out vec3 w) {
  idx = ivec3(0); w = vec3(0.0);
  if (d.z <= 0.0) return false;
  float rxy = length(d.xy);
  float theta = atan(rxy, d.z);
  float r = theta / (0.5 * PI);
  float scale = 1.0;
  if (r > rmax) { if (fade) scale = (1.0 - r) / (1.0 - rmax); r = rmax; }
  vec2 p = rxy > 0.0 ? r * d.xy / rxy : vec2(0.0);
  int ix = clamp(int((p.x + 1.0) * 0.5 * float(grid)), 0, grid - 1);
  int iy = clamp(int((p.y + 1.0) * 0.5 * float(grid)), 0, grid - 1);
  int c = iy * grid + ix;
  int s0 = fetchI(CS, c), s1 = fetchI(CS, c + 1);
  float best = -1e30; ivec3 bi = ivec3(0); vec3 bb = vec3(1.0, 0.0, 0.0);
  for (int k = s0; k < s1; k++) {
    int t = fetchI(CT, k);
    ivec3 ti = ivec3(texelFetch(T, ivec2(t, 0), 0).xyz + 0.5);
    vec2 a = texelFetch(P, ivec2(ti.x, 0), 0).xy;
    vec2 b = texelFetch(P, ivec2(ti.y, 0), 0).xy;
    vec2 cc = texelFetch(P, ivec2(ti.z, 0), 0).xy;
    float det = (b.y - cc.y) * (a.x - cc.x) + (cc.x - b.x) * (a.y - cc.y);
    if (det == 0.0) continue;
    float l0 = ((b.y - cc.y) * (p.x - cc.x) + (cc.x - b.x) * (p.y - cc.y)) / det;
    float l1 = ((cc.y - a.y) * (p.x - cc.x) + (a.x - cc.x) * (p.y - cc.y)) / det;
    float l2 = 1.0 - l0 - l1;
    float m = min(l0, min(l1, l2));
    if (m > best) { best = m; bi = ti; bb = vec3(l0, l1, l2); if (m >= 0.0) break; }
  }
  bb = max(bb, vec3(0.0));
  bb /= (bb.x + bb.y + bb.z);
  idx = bi; w = bb * scale;
  return true;
}

vec3 envAt(vec3 d) {
  float phi = atan(d.y, d.x); if (phi < 0.0) phi += 2.0 * PI;
  float el = asin(clamp(d.z / length(d), -1.0, 1.0));
  return texture(uEnv, vec2(phi / (2.0 * PI), 0.5 - el / PI)).rgb;
}

vec4 accR[MAXG]; vec4 accG[MAXG]; vec4 accB[MAXG];
vec3 sliceSum; vec2 gSt; float gLod; int gLights;

// slice mode: the reconstruction's row for direction pair (v, l) applied to the slice samples
vec3 sliceValue(int v, int l) {
  int n = v * gLights + l;
  int a = fetchI(uRowPtr, n), b = fetchI(uRowPtr, n + 1);
  vec3 x = vec3(0.0);
  for (int k = a; k < b; k++) {
    vec2 e = texelFetch(uEntries, ivec2(k % 1024, k / 1024), 0).xy;
    x += e.y * textureLod(uSlices, vec3(gSt, e.x), gLod).rgb;
  }
  return max(x, vec3(0.0));
}

void addTap(int v, int l, vec3 wt) {
  if (uSource == 1) { sliceSum += wt * sliceValue(v, l); return; }
  for (int g = 0; g < MAXG; g++) {
    if (g >= uLayers) break;
    vec4 a = texelFetch(uAbrdf, ivec2(l, v * uLayers + g), 0);
    accR[g] += wt.r * a; accG[g] += wt.g * a; accB[g] += wt.b * a;
  }
}

void main() {
  vec3 n = normalize(vNor);
  vec3 t = vTan - dot(vTan, n) * n; t = normalize(t);
  vec3 b = cross(n, t);
  if (!gl_FrontFacing) { n = -n; b = -b; }
  vec2 texel = vec2(vUv.x / uPitch, -vUv.y / uPitch);  // texel units: x along columns, y along rows
  if (uMode == 1) {
    ivec2 tc = ivec2(floor(texel));
    int col = ((tc.x % int(uTexSize.x)) + int(uTexSize.x)) % int(uTexSize.x);
    int row = ((tc.y % int(uTexSize.y)) + int(uTexSize.y)) % int(uTexSize.y);
    // 12 bits each: column in R and the low half of G, row in the high half of G and B; A = covered
    outColor = vec4(float(col % 256), float(col / 256 + 16 * (row % 16)), float(row / 16), 255.0) / 255.0;
    return;
  }
  // mip level as btfscan.render picks it: log2 of the pixel's footprint in texels along the larger
  // image axis; a step longer than a quarter of the shape is a uv seam, not a footprint
  vec2 st = texel / uTexSize;
  float sx = length(dFdx(vUv)), sy = length(dFdy(vUv));
  sx = sx > uSeamMm ? 0.0 : sx; sy = sy > uSeamMm ? 0.0 : sy;
  float lod = log2(max(max(sx, sy) / uPitch, 1.0));
  gSt = st; gLod = lod; gLights = textureSize(uLP, 0).x; sliceSum = vec3(0.0);
  for (int g = 0; g < MAXG; g++) { accR[g] = vec4(0.0); accG[g] = vec4(0.0); accB[g] = vec4(0.0); }
  vec3 vw = uCam - vPos;
  vec3 lv = vec3(dot(t, vw), dot(b, vw), dot(n, vw));
  float vn = length(lv);
  if (lv.z < 1e-3 * vn) lv.z = 1e-3 * vn;
  ivec3 vi; vec3 vwk;
  lookupTaps(lv, uVP, uVT, uVCS, uVCT, uVRmax, uVGrid, false, vi, vwk);
  if (uLightKind == 2) {
    for (int k = 0; k < 4096; k++) {
      if (k >= uNLights) break;
      vec4 ld = texelFetch(uEnvDirs, ivec2(k, 0), 0);
      vec3 e = ld.w * envAt(t * ld.x + b * ld.y + n * ld.z);
      if (e == vec3(0.0)) continue;
      for (int j = 0; j < 3; j++) if (vwk[j] > 0.0) addTap(vi[j], k, vwk[j] * e);
    }
  } else {
    vec3 l = uLightVec; vec3 e = uLightRgb;
    if (uLightKind == 1) { l = uLightVec - vPos; e = uLightRgb / dot(l, l); }
    vec3 ll = vec3(dot(t, l), dot(b, l), dot(n, l));
    ivec3 li; vec3 lwk;
    if (lookupTaps(ll, uLP, uLT, uLCS, uLCT, uLRmax, uLGrid, true, li, lwk)) {
      for (int j = 0; j < 3; j++) {
        if (vwk[j] == 0.0) continue;
        for (int k = 0; k < 3; k++) if (lwk[k] > 0.0) addTap(vi[j], li[k], vwk[j] * lwk[k] * e);
      }
    }
  }
  // eigen-images at the texel position: texel (r, c) centred at uv = ((c + 0.5), -(r + 0.5)) * pitch
  vec3 oR = vec3(0.0), oG = vec3(0.0), oB = vec3(0.0);
  float k0 = float(uK.x), k1 = float(uK.x + uK.y);
  for (int g = 0; g < MAXG; g++) {
    if (g >= uLayers) break;
    vec4 e = textureLod(uEigen, vec3(st, float(g)), lod);
    vec4 kk = vec4(4 * g) + vec4(0.0, 1.0, 2.0, 3.0);
    vec4 m0 = vec4(lessThan(kk, vec4(k0)));
    vec4 m1 = vec4(lessThan(kk, vec4(k1))) - m0;
    vec4 m2 = vec4(1.0) - m0 - m1;
    vec4 pr = accR[g] * e, pg = accG[g] * e, pb = accB[g] * e;
    oR += vec3(dot(pr, m0), dot(pr, m1), dot(pr, m2));
    oG += vec3(dot(pg, m0), dot(pg, m1), dot(pg, m2));
    oB += vec3(dot(pb, m0), dot(pb, m1), dot(pb, m2));
  }
  vec3 rgb = uSource == 1 ? sliceSum : vec3((uColour * oR).r, (uColour * oG).g, (uColour * oB).b);
  if (uMode == 2) { outColor = vec4(rgb, 1.0); return; }
  vec3 x = clamp(rgb * uExposure, 0.0, 1.0);
  outColor = vec4(encode(x), 1.0);
}
`.replace("void main() {", `
float encode1(float x) {
  float n = float(textureSize(uSrgb, 0).x - 1);
  float f = x * n; int i = int(floor(f)); int j = min(i + 1, int(n));
  float a = texelFetch(uSrgb, ivec2(i, 0), 0).r, c = texelFetch(uSrgb, ivec2(j, 0), 0).r;
  return mix(a, c, f - float(i));
}
vec3 encode(vec3 x) { return vec3(encode1(x.r), encode1(x.g), encode1(x.b)); }
void main() {`);

// the environment behind the shape (nearest texel of the map itself, as btfscan.render draws it)
const BG_VERT = `#version 300 es
precision highp float;
const vec2 P[3] = vec2[3](vec2(-1.0, -1.0), vec2(3.0, -1.0), vec2(-1.0, 3.0));
out vec2 vNdc;
void main() { vNdc = P[gl_VertexID]; gl_Position = vec4(P[gl_VertexID], 0.999, 1.0); }`;
const BG_FRAG = `#version 300 es
precision highp float;
#define PI 3.141592653589793
in vec2 vNdc;
uniform sampler2D uBg;
uniform sampler2D uSrgb;
uniform vec3 uRight, uUp, uFwd;
uniform float uTanX, uTanY, uExposure;
out vec4 outColor;
float encode1(float x) {
  float n = float(textureSize(uSrgb, 0).x - 1);
  float f = x * n; int i = int(floor(f)); int j = min(i + 1, int(n));
  return mix(texelFetch(uSrgb, ivec2(i, 0), 0).r, texelFetch(uSrgb, ivec2(j, 0), 0).r, f - float(i));
}
void main() {
  vec3 d = normalize(uFwd + uRight * vNdc.x * uTanX + uUp * vNdc.y * uTanY);
  float el = asin(clamp(d.z, -1.0, 1.0));
  float az = mod(atan(d.y, d.x), 2.0 * PI);
  ivec2 sz = textureSize(uBg, 0);
  int r = clamp(int((0.5 - el / PI) * float(sz.y)), 0, sz.y - 1);
  int c = clamp(int(az / (2.0 * PI) * float(sz.x)), 0, sz.x - 1);
  vec3 x = clamp(texelFetch(uBg, ivec2(c, r), 0).rgb * uExposure, 0.0, 1.0);
  outColor = vec4(encode1(x.r), encode1(x.g), encode1(x.b), 1.0);
}`;

function compile(gl, type, src) {
  const s = gl.createShader(type);
  gl.shaderSource(s, src);
  gl.compileShader(s);
  if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) throw new Error(gl.getShaderInfoLog(s));
  return s;
}

function program(gl, vs, fs) {
  const p = gl.createProgram();
  gl.attachShader(p, compile(gl, gl.VERTEX_SHADER, vs));
  gl.attachShader(p, compile(gl, gl.FRAGMENT_SHADER, fs));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) throw new Error(gl.getProgramInfoLog(p));
  const u = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; i++) {
    const name = gl.getActiveUniform(p, i).name.replace(/\[0\]$/, "");
    u[name] = gl.getUniformLocation(p, name);
  }
  return { p, u };
}

// texel layers (half-float RGBA) wrapped as a tile, bilinear and mip-mapped like the CPU renderer's pyramid
function tiledLayers(gl, w, h, layers, data) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D_ARRAY, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage3D(gl.TEXTURE_2D_ARRAY, 0, gl.RGBA16F, w, h, layers, 0, gl.RGBA, gl.HALF_FLOAT, data);
  gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_S, gl.REPEAT);
  gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_WRAP_T, gl.REPEAT);
  gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
  gl.texParameteri(gl.TEXTURE_2D_ARRAY, gl.TEXTURE_MIN_FILTER, gl.LINEAR_MIPMAP_LINEAR);
  gl.generateMipmap(gl.TEXTURE_2D_ARRAY);
  return t;
}

function dataTex(gl, internal, format, type, w, h, data) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage2D(gl.TEXTURE_2D, 0, internal, w, h, 0, format, type, data);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.NEAREST);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE);
  gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE);
  return t;
}

// an integer list as a 64-wide R32F texture (exact below 2^24)
function listTex(gl, values) {
  const h = Math.max(1, Math.ceil(values.length / 64));
  const a = new Float32Array(64 * h);
  a.set(values);
  return dataTex(gl, gl.R32F, gl.RED, gl.FLOAT, 64, h, a);
}

function tableTextures(gl, table) {
  const n = table.count, nt = table.triangles.length / 3;
  return {
    P: dataTex(gl, gl.RG32F, gl.RG, gl.FLOAT, n, 1, new Float32Array(table.points)),
    T: dataTex(gl, gl.RGB32F, gl.RGB, gl.FLOAT, nt, 1, new Float32Array(table.triangles)),
    CS: listTex(gl, table.cell_start),
    CT: listTex(gl, table.cell_tris),
    rmax: table.r_max,
    grid: Math.round(Math.sqrt(table.cell_start.length - 1)),
  };
}

export class Renderer {
  // layers: the most texture layers of factors any of the BTFs has (the shader's loops are that long)
  constructor(canvas, { layers = MAX_LAYERS } = {}) {
    const gl = canvas.getContext("webgl2", { antialias: false, preserveDrawingBuffer: true, alpha: false });
    if (!gl) throw new Error("this browser has no WebGL2");
    this.gl = gl;
    this.canvas = canvas;
    this.maxLayers = Math.max(1, Math.min(MAX_LAYERS, layers));
    this.shade = program(gl, VERT, FRAG(this.maxLayers));
    this.bg = program(gl, BG_VERT, BG_FRAG);
    this.btfs = [];
    this.mesh = null;
    this.envs = {};
    this.floatTarget = !!gl.getExtension("EXT_color_buffer_float");
  }

  setSrgb(lut) {
    const gl = this.gl;
    this.srgb = dataTex(gl, gl.R32F, gl.RED, gl.FLOAT, lut.length, 1, new Float32Array(lut));
  }

  addBtf(desc, tex) {
    if (desc.source === "slices") return this.addSlices(desc, tex);
    const gl = this.gl;
    const eig = tex.arrays.eigen, abr = tex.arrays.abrdf;
    const [G, H, W] = eig.shape;
    if (G > this.maxLayers) throw new Error(`${desc.name}: ${4 * G} components; this page was set up for at most ${4 * this.maxLayers}`);
    const e = tiledLayers(gl, W, H, G, eig.data);
    const [VG, L] = abr.shape;
    const a = dataTex(gl, gl.RGBA16F, gl.RGBA, gl.HALF_FLOAT, L, VG, abr.data);
    this.btfs.push({
      desc, eigen: e, abrdf: a, layers: G, light: tableTextures(gl, desc.light_table),
      view: tableTextures(gl, desc.view_table),
    });
  }

  addSlices(desc, tex) {
    const gl = this.gl;
    const img = tex.arrays.slices, rp = tex.arrays.row_ptr, en = tex.arrays.entries;
    const [S, H, W] = img.shape;
    const t = tiledLayers(gl, W, H, S, img.data);
    const nnz = en.shape[0], eh = Math.max(1, Math.ceil(nnz / 1024));
    const e = new Float32Array(2 * 1024 * eh);
    e.set(en.data);
    this.btfs.push({
      desc, slices: t, rowPtr: listTex(gl, rp.data), entries: dataTex(gl, gl.RG32F, gl.RG, gl.FLOAT, 1024, eh, e),
      layers: 0, light: tableTextures(gl, desc.light_table), view: tableTextures(gl, desc.view_table),
    });
  }

  setMesh(blob) {
    const gl = this.gl;
    if (this.mesh) { gl.deleteVertexArray(this.mesh.vao); gl.deleteBuffer(this.mesh.vb); gl.deleteBuffer(this.mesh.ib); }
    const v = blob.arrays.vertices.data, f = blob.arrays.faces.data;
    const vao = gl.createVertexArray();
    gl.bindVertexArray(vao);
    const vb = gl.createBuffer();
    gl.bindBuffer(gl.ARRAY_BUFFER, vb);
    gl.bufferData(gl.ARRAY_BUFFER, v, gl.STATIC_DRAW);
    const stride = 11 * 4;
    [[0, 3, 0], [1, 3, 3], [2, 3, 6], [3, 2, 9]].forEach(([loc, n, off]) => {
      gl.enableVertexAttribArray(loc);
      gl.vertexAttribPointer(loc, n, gl.FLOAT, false, stride, off * 4);
    });
    const ib = gl.createBuffer();
    gl.bindBuffer(gl.ELEMENT_ARRAY_BUFFER, ib);
    gl.bufferData(gl.ELEMENT_ARRAY_BUFFER, f, gl.STATIC_DRAW);
    gl.bindVertexArray(null);
    this.mesh = { vao, vb, ib, count: f.length, vertices: v, bounds: blob.header.bounds };
  }

  setEnvironment(i, name, blob) {
    const gl = this.gl;
    const pre = blob.arrays.prefiltered, bg = blob.arrays.background;
    const envTex = dataTex(gl, gl.RGBA32F, gl.RGBA, gl.FLOAT, pre.shape[1], pre.shape[0], pre.data);
    // bilinear by hand is not needed: RGBA32F is sampled with texture(); make it filter like the CPU
    // renderer's bilinear look-up where the browser can (OES_texture_float_linear), else nearest
    if (gl.getExtension("OES_texture_float_linear")) {
      gl.bindTexture(gl.TEXTURE_2D, envTex);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MIN_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_MAG_FILTER, gl.LINEAR);
      gl.texParameteri(gl.TEXTURE_2D, gl.TEXTURE_WRAP_S, gl.REPEAT);
    }
    const bgTex = dataTex(gl, gl.RGBA32F, gl.RGBA, gl.FLOAT, bg.shape[1], bg.shape[0], bg.data);
    const lv = blob.arrays.light_vectors.data, w = blob.arrays.weights.data;
    const nl = w.length;
    const d = new Float32Array(4 * nl);
    for (let k = 0; k < nl; k++) { d.set(lv.subarray(3 * k, 3 * k + 3), 4 * k); d[4 * k + 3] = w[k]; }
    const dirs = dataTex(gl, gl.RGBA32F, gl.RGBA, gl.FLOAT, nl, 1, d);
    this.envs[`${i}/${name}`] = { env: envTex, bg: bgTex, dirs, count: nl };
  }

  // draw every BTF in its own viewport (side by side) with one camera and one light
  draw(state, { mode = 0, target = null } = {}) {
    const gl = this.gl;
    const W = target ? target.width : this.canvas.width, H = target ? target.height : this.canvas.height;
    gl.bindFramebuffer(gl.FRAMEBUFFER, target ? target.fb : null);
    gl.disable(gl.CULL_FACE);
    gl.enable(gl.DEPTH_TEST);
    gl.viewport(0, 0, W, H);
    gl.clearColor(0, 0, 0, mode === 1 ? 0 : 1);
    gl.clear(gl.COLOR_BUFFER_BIT | gl.DEPTH_BUFFER_BIT);
    const n = this.btfs.length;
    const vw = Math.floor(W / n);
    for (let i = 0; i < n; i++) {
      gl.viewport(i * vw, 0, vw, H);
      const cam = cameraOf(state.camera, vw, H);
      const env = state.light.kind === "environment" ? this.envs[`${i}/${state.light.env}`] : null;
      if (env && mode === 0) this.drawBackground(env, cam, state.exposure);
      this.drawBtf(this.btfs[i], cam, state, env, mode);
    }
  }

  drawBackground(env, cam, exposure) {
    const gl = this.gl, { p, u } = this.bg;
    gl.useProgram(p);
    gl.depthMask(false);
    gl.activeTexture(gl.TEXTURE0); gl.bindTexture(gl.TEXTURE_2D, env.bg); gl.uniform1i(u.uBg, 0);
    gl.activeTexture(gl.TEXTURE1); gl.bindTexture(gl.TEXTURE_2D, this.srgb); gl.uniform1i(u.uSrgb, 1);
    gl.uniform3fv(u.uRight, cam.right); gl.uniform3fv(u.uUp, cam.up); gl.uniform3fv(u.uFwd, cam.fwd);
    gl.uniform1f(u.uTanX, cam.tanY * cam.aspect); gl.uniform1f(u.uTanY, cam.tanY);
    gl.uniform1f(u.uExposure, exposure);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.depthMask(true);
  }

  drawBtf(b, cam, state, env, mode) {
    const gl = this.gl, { p, u } = this.shade;
    gl.useProgram(p);
    let unit = 0;
    const bind = (name, tex, kind = gl.TEXTURE_2D) => {
      gl.activeTexture(gl.TEXTURE0 + unit); gl.bindTexture(kind, tex); gl.uniform1i(u[name], unit); unit++;
    };
    const slices = b.desc.source === "slices";
    bind("uEigen", slices ? null : b.eigen, gl.TEXTURE_2D_ARRAY);
    bind("uAbrdf", slices ? null : b.abrdf);
    bind("uSlices", slices ? b.slices : null, gl.TEXTURE_2D_ARRAY);
    bind("uRowPtr", slices ? b.rowPtr : null);
    bind("uEntries", slices ? b.entries : null);
    gl.uniform1i(u.uSource, slices ? 1 : 0);
    bind("uLP", b.light.P); bind("uLT", b.light.T); bind("uLCS", b.light.CS); bind("uLCT", b.light.CT);
    bind("uVP", b.view.P); bind("uVT", b.view.T); bind("uVCS", b.view.CS); bind("uVCT", b.view.CT);
    bind("uSrgb", this.srgb);
    bind("uEnv", env ? env.env : this.srgb);
    bind("uEnvDirs", env ? env.dirs : this.srgb);
    const d = b.desc;
    gl.uniform1f(u.uLRmax, b.light.rmax); gl.uniform1f(u.uVRmax, b.view.rmax);
    gl.uniform1i(u.uLGrid, b.light.grid); gl.uniform1i(u.uVGrid, b.view.grid);
    gl.uniform1i(u.uLayers, b.layers);
    gl.uniform3i(u.uK, d.components[0], d.components[1], d.components[2]);
    gl.uniformMatrix3fv(u.uColour, false, new Float32Array(d.colour_matrix.flat()));
    gl.uniform2f(u.uTexSize, d.width, d.height);
    gl.uniform1f(u.uPitch, d.pixel_pitch_mm);
    const [lo, hi] = this.mesh.bounds;
    gl.uniform1f(u.uSeamMm, 0.25 * Math.hypot(hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]));
    gl.uniform3fv(u.uCam, cam.position);
    gl.uniformMatrix4fv(u.uViewProj, false, cam.viewProj);
    const L = lightOf(state.light);
    gl.uniform1i(u.uLightKind, env ? 2 : L.kind);
    gl.uniform3fv(u.uLightVec, L.vec);
    gl.uniform3fv(u.uLightRgb, L.rgb);
    gl.uniform1i(u.uNLights, env ? env.count : 0);
    gl.uniform1f(u.uExposure, state.exposure);
    gl.uniform1i(u.uMode, mode);
    gl.bindVertexArray(this.mesh.vao);
    gl.drawElements(gl.TRIANGLES, this.mesh.count, gl.UNSIGNED_INT, 0);
    gl.bindVertexArray(null);
  }

  // the texel under canvas pixel (x, y) (CSS pixels from the top left): {btf, row, col} or null
  pick(state, x, y) {
    const gl = this.gl, W = this.canvas.width, H = this.canvas.height;
    const fb = gl.createFramebuffer(), tex = gl.createTexture(), depth = gl.createRenderbuffer();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA8, W, H, 0, gl.RGBA, gl.UNSIGNED_BYTE, null);
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, W, H);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
    const px = Math.floor(x * W / this.canvas.clientWidth), py = H - 1 - Math.floor(y * H / this.canvas.clientHeight);
    this.draw(state, { mode: 1, target: { fb, width: W, height: H } });
    const out = new Uint8Array(4);
    gl.readPixels(px, py, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, out);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.deleteFramebuffer(fb); gl.deleteTexture(tex); gl.deleteRenderbuffer(depth);
    if (out[3] === 0) return null;
    const vw = Math.floor(W / this.btfs.length);
    return { btf: Math.min(this.btfs.length - 1, Math.floor(px / vw)),
             col: out[0] + 256 * (out[1] & 15), row: (out[1] >> 4) + 16 * out[2] };
  }

  // linear RGB of the whole canvas as a Float32Array (rows top-down, 4 values a pixel), when the
  // browser can render to float targets; else null
  linearPixels(state) {
    if (!this.floatTarget) return null;
    const gl = this.gl, W = this.canvas.width, H = this.canvas.height;
    const fb = gl.createFramebuffer(), tex = gl.createTexture(), depth = gl.createRenderbuffer();
    gl.bindTexture(gl.TEXTURE_2D, tex);
    gl.texImage2D(gl.TEXTURE_2D, 0, gl.RGBA32F, W, H, 0, gl.RGBA, gl.FLOAT, null);
    gl.bindRenderbuffer(gl.RENDERBUFFER, depth);
    gl.renderbufferStorage(gl.RENDERBUFFER, gl.DEPTH_COMPONENT24, W, H);
    gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
    gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0, gl.TEXTURE_2D, tex, 0);
    gl.framebufferRenderbuffer(gl.FRAMEBUFFER, gl.DEPTH_ATTACHMENT, gl.RENDERBUFFER, depth);
    this.draw(state, { mode: 2, target: { fb, width: W, height: H } });
    const out = new Float32Array(4 * W * H);
    gl.readPixels(0, 0, W, H, gl.RGBA, gl.FLOAT, out);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.deleteFramebuffer(fb); gl.deleteTexture(tex); gl.deleteRenderbuffer(depth);
    const flipped = new Float32Array(out.length);
    for (let r = 0; r < H; r++) flipped.set(out.subarray((H - 1 - r) * 4 * W, (H - r) * 4 * W), r * 4 * W);
    return flipped;
  }
}

// btfscan.render.Camera: orbit about the target, vertical field of view, +z up
export function cameraOf(c, width, height) {
  const rad = Math.PI / 180;
  const a = c.azimuth * rad, e = c.elevation * rad;
  const dir = [Math.cos(e) * Math.cos(a), Math.cos(e) * Math.sin(a), Math.sin(e)];
  const pos = [0, 1, 2].map((i) => c.target[i] + c.distance * dir[i]);
  const fwd = norm(dir.map((x) => -x));
  const right = norm(cross(fwd, [0, 0, 1]));
  const up = cross(right, fwd);
  const tanY = Math.tan(c.fov * rad / 2), aspect = width / height;
  const near = Math.max(1e-3, c.near ?? c.distance * 1e-3), far = c.distance * 20 + 1000;
  // view: rows right, up, -fwd; projection: perspective with the same focal length as the CPU camera
  const V = [right, up, fwd.map((x) => -x)];
  const t = V.map((r) => -dot(r, pos));
  const f = 1 / tanY;
  const P = [[f / aspect, 0, 0, 0], [0, f, 0, 0], [0, 0, (far + near) / (near - far), 2 * far * near / (near - far)], [0, 0, -1, 0]];
  const Vm = [[...V[0], t[0]], [...V[1], t[1]], [...V[2], t[2]], [0, 0, 0, 1]];
  const M = new Float32Array(16);
  for (let i = 0; i < 4; i++) for (let j = 0; j < 4; j++) {
    let s = 0;
    for (let k = 0; k < 4; k++) s += P[i][k] * Vm[k][j];
    M[j * 4 + i] = s;  // column-major
  }
  return { position: new Float32Array(pos), right: new Float32Array(right), up: new Float32Array(up),
           fwd: new Float32Array(fwd), viewProj: M, tanY, aspect };
}

// btfscan.render lights: a point light on an orbit delivers `irradiance` at the target
export function lightOf(l) {
  const rad = Math.PI / 180;
  const a = l.azimuth * rad, e = l.elevation * rad;
  const d = [Math.cos(e) * Math.cos(a), Math.cos(e) * Math.sin(a), Math.sin(e)];
  const irr = l.irradiance ?? 1;
  if (l.kind === "point") {
    const r = l.distance;
    return { kind: 1, vec: new Float32Array(d.map((x, i) => (l.target?.[i] ?? 0) + r * x)),
             rgb: new Float32Array([irr * r * r, irr * r * r, irr * r * r]) };
  }
  return { kind: 0, vec: new Float32Array(d), rgb: new Float32Array([irr, irr, irr]) };
}

function dot(a, b) { return a[0] * b[0] + a[1] * b[1] + a[2] * b[2]; }
function cross(a, b) { return [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]; }
function norm(a) { const n = Math.hypot(...a); return a.map((x) => x / n); }

// the binary container of btfscan.web's responses: uint32 header length, JSON header, arrays
export async function unpack(response) {
  if (!response.ok) throw new Error(`${response.url}: ${response.status}`);
  const buf = await response.arrayBuffer();
  const n = new DataView(buf).getUint32(0, true);
  const header = JSON.parse(new TextDecoder().decode(new Uint8Array(buf, 4, n)));
  const base = 4 + n;
  const types = { float32: Float32Array, float16: Uint16Array, uint32: Uint32Array, int32: Int32Array, uint8: Uint8Array };
  const arrays = {};
  for (const a of header.arrays) {
    const T = types[a.dtype];
    const count = a.shape.reduce((x, y) => x * y, 1);
    arrays[a.name] = { data: new T(buf, base + a.offset, count), shape: a.shape };
  }
  return { header, arrays };
}
