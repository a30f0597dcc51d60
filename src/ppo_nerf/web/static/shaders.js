// GLSL ES 3.00 sources, generated from the bundle's manifest so every size is a compile-time constant.
//
// The maths mirror the PyTorch renderer exactly (ppo_nerf.web.bundle builds the reference):
//   rays     pixel centres, OpenGL camera (+y up, looks down -z), slab test against the box, near >= 0
//   bins     n_bins uniform intervals over [near, far], evaluated at their midpoints
//   field    hash encoding (dense levels first, then hashed) -> density MLP -> exp(min(h0 + bias, 15));
//            [SH(direction), h1..] -> colour MLP -> sigmoid
//   policy   [Fourier(direction), grid alpha at the midpoints] -> actor MLP (the origin's Fourier
//            features are the same for every pixel: the CPU folds them into the first bias)
//   render   front-to-back alpha compositing; occupancy and PPO modes stop below the transmittance
//            threshold (early termination); samples per pixel go to the colour target's alpha.
//
// MLP weights live in uniform blocks as mat4 tiles (tile (o, i) holds W[4o..4o+3, 4i..4i+3], column
// major): every pixel reads the same weight at the same time, which is what uniform memory is for.
// The policy (~300 KB) goes to uniform blocks too where the GPU allows 64 KiB blocks (desktop GPUs,
// SwiftShader), else its tiles sit in an RGBA32F texture.

export const HEADER = `#version 300 es
precision highp float;
precision highp int;
precision highp sampler2D;
precision highp usampler2D;
precision highp sampler3D;
`;

export const FULLSCREEN_VS = `#version 300 es
void main() {
  // one triangle covering the viewport
  vec2 p = vec2(float((gl_VertexID << 1) & 2), float(gl_VertexID & 2));
  gl_Position = vec4(p * 2.0 - 1.0, 0.0, 1.0);
}
`;

const f = (x) => {
  const s = Number(x).toPrecision(9);
  return s.includes(".") || s.includes("e") ? s : `${s}.0`;
};
const ceil4 = (n) => Math.ceil(n / 4);

// --------------------------------------------------------------------------- shared pieces

const CAMERA = `
uniform vec3 uOrigin;
uniform mat3 uRot;       // camera-to-world rotation
uniform vec4 uIntr;      // fx, fy, cx, cy in pixels of the render target
uniform vec2 uSize;      // render target width, height
uniform vec3 uAabbMin;
uniform vec3 uAabbMax;

void cameraRay(out vec3 o, out vec3 d) {
  float u = gl_FragCoord.x;               // = column + 0.5
  float v = uSize.y - gl_FragCoord.y;     // = row from the top + 0.5
  vec3 dc = vec3((u - uIntr.z) / uIntr.x, -(v - uIntr.w) / uIntr.y, -1.0);
  d = uRot * dc;
  d = d / length(d);
  o = uOrigin;
}

vec2 intersectBox(vec3 o, vec3 d) {
  vec3 dd = mix(d, vec3(1e-12), lessThan(abs(d), vec3(1e-12)));
  vec3 inv = 1.0 / dd;
  vec3 t0 = (uAabbMin - o) * inv;
  vec3 t1 = (uAabbMax - o) * inv;
  vec3 tmin = min(t0, t1);
  vec3 tmax = max(t0, t1);
  float near = max(max(max(tmin.x, tmin.y), tmin.z), 0.0);
  float far = min(min(tmax.x, tmax.y), tmax.z);
  return vec2(near, max(far, near));
}
`;

function gridCode(res) {
  return `
uniform sampler3D uGrid;  // RG8: r = occupied bit, g = EMA opacity (0..1)
const int GRID_RES = ${res};
vec2 gridAt(vec3 x) {
  vec3 u = (x - uAabbMin) / (uAabbMax - uAabbMin);
  ivec3 ijk = clamp(ivec3(u * float(GRID_RES)), ivec3(0), ivec3(GRID_RES - 1));
  return texelFetch(uGrid, ijk.zyx, 0).rg;   // flat index (i * r + j) * r + k, i along x
}
`;
}

function shCode(degree) {
  // tiny-cuda-nn's real spherical harmonics (ppo_nerf/encodings/spherical_harmonics.py)
  const n = degree * degree;
  const lines = ["c[0] = 0.28209479177387814;"];
  if (degree > 1) lines.push("c[1] = -0.48860251190291987 * y;", "c[2] = 0.48860251190291987 * z;",
    "c[3] = -0.48860251190291987 * x;");
  if (degree > 2) lines.push("c[4] = 1.0925484305920792 * xy;", "c[5] = -1.0925484305920792 * yz;",
    "c[6] = 0.94617469575755997 * z2 - 0.31539156525251999;", "c[7] = -1.0925484305920792 * xz;",
    "c[8] = 0.54627421529603959 * (x2 - y2);");
  if (degree > 3) lines.push("c[9] = 0.59004358992664352 * y * (y2 - 3.0 * x2);",
    "c[10] = 2.8906114426405538 * xy * z;", "c[11] = 0.45704579946446572 * y * (1.0 - 5.0 * z2);",
    "c[12] = 0.3731763325901154 * z * (5.0 * z2 - 3.0);", "c[13] = 0.45704579946446572 * x * (1.0 - 5.0 * z2);",
    "c[14] = 1.4453057213202769 * z * (x2 - y2);", "c[15] = 0.59004358992664352 * x * (3.0 * y2 - x2);");
  return `
const int SH_DIM = ${n};
void shEncode(vec3 d, out float c[${Math.max(n, 1)}]) {
  float x = d.x, y = d.y, z = d.z;
  float x2 = x * x, y2 = y * y, z2 = z * z, xy = x * y, yz = y * z, xz = x * z;
  ${lines.join("\n  ")}
}
`;
}

// --------------------------------------------------------------------------- field

/** Layout of the field's uniform blocks: one block per weight matrix, one for all biases. */
export function fieldLayout(manifest) {
  const fl = manifest.field;
  const t = manifest.tensors;
  const layers = [];
  let bias = 0;
  const add = (name, relu) => {
    const [out, inp] = t[`${name}.weight`].shape;
    const L = { name, out, in: inp, out4: ceil4(out), in4: ceil4(inp), relu, biasOffset: bias,
      block: `W${layers.length}` };
    bias += L.out4;
    layers.push(L);
  };
  fl.density_mlp.forEach((n, i) => add(n, i < fl.density_mlp.length - 1));
  fl.color_mlp.forEach((n, i) => add(n, i < fl.color_mlp.length - 1));
  return { layers, nBias4: bias, nDensity: fl.density_mlp.length };
}

function layerCode(L) {
  return `
layout(std140) uniform ${L.block} { mat4 w${L.block}[${L.out4 * L.in4}]; };
void layer${L.block}(in vec4 x[${L.in4}], out vec4 y[${L.out4}]) {
  for (int o = 0; o < ${L.out4}; o++) {
    vec4 acc = uBias[${L.biasOffset} + o];
    for (int i = 0; i < ${L.in4}; i++) acc += w${L.block}[o * ${L.in4} + i] * x[i];
    y[o] = ${L.relu ? "max(acc, vec4(0.0))" : "acc"};
  }
}
`;
}

function fieldCode(manifest, hashWidth) {
  const g = manifest.field.grid;
  const fl = manifest.field;
  const F = g.n_features_per_level;
  const swz = ["r", "rg", "", "rgba"][F - 1];
  const vecF = F === 1 ? "float" : `vec${F}`;
  const enc = g.n_levels * F;
  const { layers, nBias4, nDensity } = fieldLayout(manifest);
  const dens = layers.slice(0, nDensity);
  const col = layers.slice(nDensity);
  const shDim = fl.sh_degree * fl.sh_degree;
  const geo = fl.geo_feat_dim;
  const nDense = g.dense.filter(Boolean).length;
  const shift = Math.log2(hashWidth);
  let body = `
uniform sampler2D uHash;   // the flat table, one row per texel
layout(std140) uniform Biases { vec4 uBias[${nBias4}]; };
const int LEVELS = ${g.n_levels};
const int RES[LEVELS] = int[LEVELS](${g.resolutions.join(", ")});
const int OFFS[LEVELS] = int[LEVELS](${g.offsets.join(", ")});
const int DENSE_LEVELS = ${nDense};
const uint HMASK = ${g.hashmap_size - 1}u;

${vecF} tableRow(int row) { return texelFetch(uHash, ivec2(row & ${hashWidth - 1}, row >> ${shift}), 0).${swz || "rgb"}; }

void encodeHash(vec3 x, out vec4 e[${ceil4(enc)}]) {
  float v[${ceil4(enc) * 4}];
  for (int i = ${enc}; i < ${ceil4(enc) * 4}; i++) v[i] = 0.0;
  for (int l = 0; l < LEVELS; l++) {
    float N = float(RES[l]);
    vec3 pos = x * N;
    vec3 c = min(floor(pos), vec3(N - 1.0));
    vec3 fr = pos - c;
    ivec3 ci = ivec3(c);
    ${vecF} acc = ${vecF}(0.0);
    for (int k = 0; k < 8; k++) {
      ivec3 b = ivec3(k & 1, (k >> 1) & 1, (k >> 2) & 1);
      ivec3 p = ci + b;
      int idx;
      if (l < DENSE_LEVELS) {
        int s = RES[l] + 1;
        idx = p.x + p.y * s + p.z * s * s;
      } else {
        idx = int((uint(p.x) ^ (uint(p.y) * 2654435761u) ^ (uint(p.z) * 805459861u)) & HMASK);
      }
      vec3 wv = mix(vec3(1.0) - fr, fr, vec3(b));
      acc += (wv.x * wv.y * wv.z) * tableRow(OFFS[l] + idx);
    }
    ${F === 1 ? "v[l] = acc;" : Array.from({ length: F }, (_, j) => `v[l * ${F} + ${j}] = acc[${j}];`).join(" ")}
  }
  for (int i = 0; i < ${ceil4(enc)}; i++) e[i] = vec4(v[4 * i], v[4 * i + 1], v[4 * i + 2], v[4 * i + 3]);
}
`;
  body += layers.map(layerCode).join("");
  const last = dens[dens.length - 1];
  const cin4 = col[0].in4;
  body += `
// sigma and colour at world point xw; sh = SH(direction) of the ray
void field(vec3 xw, in float sh[${Math.max(shDim, 1)}], out float sigma, out vec3 rgb) {
  vec3 u = clamp((xw - uAabbMin) / (uAabbMax - uAabbMin), 0.0, 1.0);
  vec4 a0[${ceil4(enc)}];
  encodeHash(u, a0);
${dens.map((L, i) => `  vec4 d${i + 1}[${L.out4}]; layer${L.block}(${i === 0 ? "a0" : `d${i}`}, d${i + 1});`).join("\n")}
  vec4 h[${last.out4}] = d${dens.length};
  sigma = exp(min(h[0].x + ${f(fl.density_bias)}, 15.0));
  float ci[${cin4 * 4}];
  for (int i = 0; i < ${shDim}; i++) ci[i] = sh[i];
  for (int j = 0; j < ${geo}; j++) ci[${shDim} + j] = h[(j + 1) >> 2][(j + 1) & 3];
  for (int i = ${shDim + geo}; i < ${cin4 * 4}; i++) ci[i] = 0.0;
  vec4 c0[${cin4}];
  for (int i = 0; i < ${cin4}; i++) c0[i] = vec4(ci[4 * i], ci[4 * i + 1], ci[4 * i + 2], ci[4 * i + 3]);
${col.map((L, i) => `  vec4 c${i + 1}[${L.out4}]; layer${L.block}(c${i}, c${i + 1});`).join("\n")}
  rgb = 1.0 / (1.0 + exp(-c${col.length}[0].xyz));
}
`;
  return body;
}

// --------------------------------------------------------------------------- policy (PPO mode)

/** Layout of the policy texture: mat4 tiles of every layer (4 texels each), then the biases. */
export function policyLayout(manifest) {
  const p = manifest.sampler.ppo;
  const t = manifest.tensors;
  const nPos = 3 * (1 + 2 * p.pos_freqs);
  const layers = [];
  let texel = 0;
  p.policy.forEach((name, i) => {
    const [out, inp] = t[`${name}.weight`].shape;
    // the first layer's origin columns are folded into its bias on the CPU, once per frame
    const first = i === 0 ? nPos : 0;
    const L = { name, out, in: inp - first, skip: first, out4: ceil4(out), in4: ceil4(inp - first),
      relu: i < p.policy.length - 1, tile: texel / 4 };
    texel += L.out4 * L.in4 * 4;
    layers.push(L);
  });
  layers.forEach((L) => { L.bias = texel; texel += L.out4; });
  return { layers, texels: texel, nPos };
}

/**
 * The policy's weights in uniform blocks where the GPU allows (every pixel reads the same weight at
 * the same time: a broadcast from uniform memory, not a texel fetch). Each layer's output rows are
 * split into blocks of at most `maxBlockBytes`; null where they would need more than `maxBlocks`.
 */
export function policyBlocks(manifest, maxBlockBytes, maxBlocks) {
  const { layers } = policyLayout(manifest);
  const blocks = [];
  let bias = 0;
  for (const [li, L] of layers.entries()) {
    const rows = Math.floor(maxBlockBytes / (L.in4 * 64));
    if (rows < 1) return null;
    for (let o0 = 0; o0 < L.out4; o0 += rows) {
      blocks.push({ name: `PB${blocks.length}`, layer: li, o0, o1: Math.min(L.out4, o0 + rows) });
    }
    if (li > 0) { L.biasVec = bias; bias += L.out4; }
  }
  if (blocks.length > maxBlocks) return null;
  return { blocks, layers, nBias4: bias };
}

function policyCode(manifest, width, ubo) {
  if (ubo) return policyUboCode(manifest, ubo) + policyMain(manifest, policyLayout(manifest).layers);
  const K = manifest.sampler.n_bins;
  const { layers } = policyLayout(manifest);
  const shift = Math.log2(width);
  let code = `
uniform sampler2D uPolicy;            // RGBA32F tiles
uniform vec4 uPolicyBias0[${layers[0].out4}];   // first bias + W[:, origin] @ Fourier(origin)
vec4 ptex(int t) { return texelFetch(uPolicy, ivec2(t & ${width - 1}, t >> ${shift}), 0); }
mat4 ptile(int m) { int t = 4 * m; return mat4(ptex(t), ptex(t + 1), ptex(t + 2), ptex(t + 3)); }
`;
  const words = Math.ceil(K / 32);
  layers.forEach((L, li) => {
    const last = li === layers.length - 1;
    code += `
void player${li}(in vec4 x[${L.in4}], out vec4 y[${L.out4}]${last ? `, in uint allowed[${words}]` : ""}) {
  for (int o = 0; o < ${L.out4}; o++) {${last ? `
    // logits of four intervals the mask cannot keep anyway are not worth computing
    if (((allowed[o >> 3] >> uint((o & 7) * 4)) & 15u) == 0u) { y[o] = vec4(-1e30); continue; }` : ""}
    vec4 acc = ${li === 0 ? "uPolicyBias0[o]" : `ptex(${L.bias} + o)`};
    for (int i = 0; i < ${L.in4}; i++) acc += ptile(${L.tile} + o * ${L.in4} + i) * x[i];
    y[o] = ${L.relu ? "max(acc, vec4(0.0))" : "acc"};
  }
}
`;
  });
  return code + policyMain(manifest, layers);
}

function policyUboCode(manifest, ubo) {
  const K = manifest.sampler.n_bins;
  const words = Math.ceil(K / 32);
  const { blocks, layers, nBias4 } = ubo;
  let code = `
uniform vec4 uPolicyBias0[${layers[0].out4}];   // first bias + W[:, origin] @ Fourier(origin)
uniform vec4 uPolicyBias[${Math.max(nBias4, 1)}];
${blocks.map((b) => `layout(std140) uniform ${b.name} { mat4 w${b.name}[${(b.o1 - b.o0) * layers[b.layer].in4}]; };`).join("\n")}
`;
  layers.forEach((L, li) => {
    const last = li === layers.length - 1;
    code += `
void player${li}(in vec4 x[${L.in4}], out vec4 y[${L.out4}]${last ? `, in uint allowed[${words}]` : ""}) {`;
    for (const b of blocks.filter((blk) => blk.layer === li)) {
      code += `
  for (int o = ${b.o0}; o < ${b.o1}; o++) {${last ? `
    if (((allowed[o >> 3] >> uint((o & 7) * 4)) & 15u) == 0u) { y[o] = vec4(-1e30); continue; }` : ""}
    vec4 acc = ${li === 0 ? "uPolicyBias0[o]" : `uPolicyBias[${L.biasVec} + o]`};
    for (int i = 0; i < ${L.in4}; i++) acc += w${b.name}[(o - ${b.o0}) * ${L.in4} + i] * x[i];
    y[o] = ${L.relu ? "max(acc, vec4(0.0))" : "acc"};
  }`;
    }
    code += `
}
`;
  });
  return code;
}

function policyMain(manifest, layers) {
  const p = manifest.sampler.ppo;
  const K = manifest.sampler.n_bins;
  const nDir = 3 * (1 + 2 * p.dir_freqs);
  const extra = p.occupancy_state === "none" ? 0 : K;
  const in4 = layers[0].in4;
  const words = Math.ceil(K / 32);
  return `
const int NBINS = ${K};
const float THRESHOLD = ${f(p.threshold)};
layout(location = 0) out uvec4 oMask0;
layout(location = 1) out uvec4 oMask1;
void main() {
  vec3 o, d;
  cameraRay(o, d);
  vec2 nf = intersectBox(o, d);
  float step = (nf.y - nf.x) / float(NBINS);
  float s[${in4 * 4}];
  // Fourier(direction, ${p.dir_freqs}) = [d, sin(2^k pi d), cos(2^k pi d) for k < ${p.dir_freqs}]
  s[0] = d.x; s[1] = d.y; s[2] = d.z;
  for (int k = 0; k < ${p.dir_freqs}; k++) {
    vec3 a = d * (exp2(float(k)) * 3.14159265358979);
    vec3 sa = sin(a), ca = cos(a);
    s[3 + 6 * k] = sa.x; s[4 + 6 * k] = sa.y; s[5 + 6 * k] = sa.z;
    s[6 + 6 * k] = ca.x; s[7 + 6 * k] = ca.y; s[8 + 6 * k] = ca.z;
  }
  uint allowed[${words}];
  for (int w = 0; w < ${words}; w++) allowed[w] = 0u;
  for (int i = 0; i < NBINS; i++) {
    float t0 = max(nf.x + float(i) * step, nf.x);
    float t1 = min(nf.x + float(i) * step + step, nf.y);
    bool valid = t1 > t0;
    vec2 g = gridAt(o + d * (0.5 * (t0 + t1)));
    bool occ = valid && g.r > 0.5;
    ${extra ? `s[${nDir} + i] = ${p.occupancy_state === "bits" ? "occ ? 1.0 : 0.0" : "valid ? g.g : 0.0"};` : ""}
    if (${p.occupancy_gate ? "occ" : "valid"}) allowed[i >> 5] |= 1u << uint(i & 31);
  }
  // nothing to decide (the ray misses the box or crosses only empty cells): the mask is empty
  uint any = 0u;
  for (int w = 0; w < ${words}; w++) any |= allowed[w];
  if (any == 0u) {
    oMask0 = uvec4(0u);
    oMask1 = uvec4(0u);
    return;
  }
  for (int i = ${nDir + extra}; i < ${in4 * 4}; i++) s[i] = 0.0;
  vec4 x0[${in4}];
  for (int i = 0; i < ${in4}; i++) x0[i] = vec4(s[4 * i], s[4 * i + 1], s[4 * i + 2], s[4 * i + 3]);
${layers.map((L, li) => `  vec4 x${li + 1}[${L.out4}]; player${li}(x${li}, x${li + 1}${li === layers.length - 1 ? ", allowed" : ""});`).join("\n")}
  uint bits[8];
  for (int w = 0; w < 8; w++) bits[w] = 0u;
  for (int i = 0; i < NBINS; i++) {
    float l = x${layers.length}[i >> 2][i & 3];
    if (1.0 / (1.0 + exp(-l)) > THRESHOLD) bits[i >> 5] |= 1u << uint(i & 31);
  }
  for (int w = 0; w < ${words}; w++) bits[w] &= allowed[w];
  oMask0 = uvec4(bits[0], bits[1], bits[2], bits[3]);
  oMask1 = uvec4(bits[4], bits[5], bits[6], bits[7]);
}
`;
}

// --------------------------------------------------------------------------- programs

/** Fragment shader of the policy pass (PPO mode only). */
export function policyFS(manifest, policyWidth, ubo = null) {
  return HEADER + CAMERA + gridCode(manifest.sampler.occupancy.resolution) + policyCode(manifest, policyWidth, ubo);
}

/** Fragment shader of the marching pass for one sampler mode: "uniform", "occupancy" or "ppo".
 *
 * Occupancy and PPO modes first gather the ray's selected intervals into a bitmask, then walk its set
 * bits: neighbouring pixels (one SIMD group) then evaluate the field together, one selected interval
 * per iteration each, instead of whenever any of them hits an interval of its own. */
export function marchFS(manifest, mode, hashWidth) {
  const s = manifest.sampler;
  const K = s.n_bins;
  const words = Math.ceil(K / 32);
  const ert = mode !== "uniform" && s.early_termination > 0;
  let gather = "";
  if (mode === "ppo") {
    gather = `
  ivec2 px = ivec2(gl_FragCoord.xy);
  uvec4 m0 = texelFetch(uMask0, px, 0);
  uvec4 m1 = texelFetch(uMask1, px, 0);
  uint words[8] = uint[8](m0.x, m0.y, m0.z, m0.w, m1.x, m1.y, m1.z, m1.w);`;
  } else if (mode === "occupancy") {
    gather = `
  uint words[8] = uint[8](0u, 0u, 0u, 0u, 0u, 0u, 0u, 0u);
  for (int i = 0; i < NBINS; i++) {
    float t0 = max(nf.x + float(i) * step, nf.x);
    float t1 = min(nf.x + float(i) * step + step, nf.y);
    if (t1 > t0 && gridAt(o + d * (0.5 * (t0 + t1))).r > 0.5) words[i >> 5] |= 1u << uint(i & 31);
  }`;
  }
  const loopHead = mode === "uniform" ? `
  for (int i = 0; i < NBINS; i++) {` : `
  int wi = 0;
  uint cur = words[0];
  for (int k = 0; k < NBINS; k++) {
    while (cur == 0u && wi < ${words - 1}) { wi++; cur = words[wi]; }
    if (cur == 0u) break;
    uint lsb = cur & (~cur + 1u);
    cur ^= lsb;
    int i = wi * 32 + int(round(log2(float(lsb))));`;
  return HEADER + CAMERA + (mode !== "uniform" ? gridCode(s.occupancy.resolution) : "") +
    shCode(manifest.field.sh_degree) + fieldCode(manifest, hashWidth) + `
uniform vec3 uBackground;
${mode === "ppo" ? "uniform usampler2D uMask0;\nuniform usampler2D uMask1;" : ""}
const int NBINS = ${K};
out vec4 oColor;
void main() {
  vec3 o, d;
  cameraRay(o, d);
  vec2 nf = intersectBox(o, d);
  float step = (nf.y - nf.x) / float(NBINS);
  float sh[${Math.max(manifest.field.sh_degree ** 2, 1)}];
  shEncode(d, sh);${gather}
  float T = 1.0;
  float opacity = 0.0;
  vec3 C = vec3(0.0);
  int n = 0;${loopHead}
    float t0 = max(nf.x + float(i) * step, nf.x);
    float t1 = min(nf.x + float(i) * step + step, nf.y);
    if (!(t1 > t0)) continue;
${ert ? `    if (T < ${f(s.early_termination)}) break;` : ""}
    float sigma;
    vec3 rgb;
    field(o + d * (0.5 * (t0 + t1)), sh, sigma, rgb);
    float alpha = 1.0 - exp(-sigma * (t1 - t0));
    float w = T * alpha;
    C += w * rgb;
    opacity += w;
    T *= 1.0 - alpha;
    n++;
  }
  C += (1.0 - opacity) * uBackground;
  // samples per pixel ride in alpha (n <= 255): one read-back gives the image and the statistics
  oColor = vec4(clamp(C, 0.0, 1.0), float(min(n, 255)) / 255.0);
}
`;
}

/** Display pass: the frame (nearest-neighbour upscaled) or its samples-per-pixel heat map. */
export const DISPLAY_FS = HEADER + `
uniform sampler2D uFrame;
uniform vec2 uCanvas;
uniform int uHeat;
uniform float uMaxSpp;
out vec4 oColor;
// Turbo colour map (Mikhailov 2019), polynomial fit
vec3 turbo(float x) {
  const vec4 kr4 = vec4(0.13572138, 4.61539260, -42.66032258, 132.13108234);
  const vec4 kg4 = vec4(0.09140261, 2.19418839, 4.84296658, -14.18503333);
  const vec4 kb4 = vec4(0.10667330, 12.64194608, -60.58204836, 110.36276771);
  const vec2 kr2 = vec2(-152.94239396, 59.28637943);
  const vec2 kg2 = vec2(4.27729857, 2.82956604);
  const vec2 kb2 = vec2(-89.90310912, 27.34824973);
  x = clamp(x, 0.0, 1.0);
  vec4 v4 = vec4(1.0, x, x * x, x * x * x);
  vec2 v2 = v4.zw * v4.z;
  return vec3(dot(v4, kr4) + dot(v2, kr2), dot(v4, kg4) + dot(v2, kg2), dot(v4, kb4) + dot(v2, kb2));
}
void main() {
  ivec2 size = textureSize(uFrame, 0);
  vec2 uv = gl_FragCoord.xy / uCanvas;
  ivec2 p = clamp(ivec2(uv * vec2(size)), ivec2(0), size - 1);
  vec4 c = texelFetch(uFrame, p, 0);
  if (uHeat == 1) {
    float spp = c.a * 255.0;
    oColor = vec4(spp < 0.5 ? vec3(0.0) : turbo(log(1.0 + spp) / log(1.0 + uMaxSpp)), 1.0);
  } else {
    oColor = vec4(c.rgb, 1.0);
  }
}
`;
