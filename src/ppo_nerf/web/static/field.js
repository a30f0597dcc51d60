// The radiance field in GLSL: hash encoding (dense levels first, then hashed) -> density MLP ->
// exp(min(h0 + bias, 15)); [SH(direction), h1..] -> colour MLP -> sigmoid, as the PyTorch field.
//
// MLP weights live in uniform blocks as mat4 tiles (tile (o, i) holds W[4o..4o+3, 4i..4i+3], column
// major): every pixel reads the same weight at the same time, which is what uniform memory is for.

import { ceil4, glslFloat } from "./glsl.js";

export function shCode(degree) {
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

export function fieldCode(manifest, hashWidth) {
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
  vec3 u = sceneUnit(xw);
  vec4 a0[${ceil4(enc)}];
  encodeHash(u, a0);
${dens.map((L, i) => `  vec4 d${i + 1}[${L.out4}]; layer${L.block}(${i === 0 ? "a0" : `d${i}`}, d${i + 1});`).join("\n")}
  vec4 h[${last.out4}] = d${dens.length};
  sigma = exp(min(h[0].x + ${glslFloat(fl.density_bias)}, 15.0));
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
