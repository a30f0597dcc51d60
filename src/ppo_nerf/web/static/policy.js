// The policy pass's GLSL (PPO mode): per pixel, [Fourier(direction), grid alpha at the midpoints] -> actor
// MLP -> the bitmask of the intervals the marching pass evaluates. The origin's Fourier features are
// the same for every pixel: the CPU folds them into the first bias (Renderer.policyBias0).
//
// The policy (~300 KB) goes to uniform blocks as mat4 tiles, as the field's MLPs, where the GPU allows
// 64 KiB blocks (desktop GPUs, SwiftShader), else its tiles sit in an RGBA32F texture.

import { CAMERA, RAY_BINS, spaceCode, ceil4, glslFloat, gridCode, HEADER } from "./glsl.js";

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
const float THRESHOLD = ${glslFloat(p.threshold)};
layout(location = 0) out uvec4 oMask0;
layout(location = 1) out uvec4 oMask1;
void main() {${RAY_BINS}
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
    vec2 tt = binAt(bins, i);
    float t0 = tt.x;
    float t1 = tt.y;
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

/** Fragment shader of the policy pass (PPO mode only). */
export function policyFS(manifest, policyWidth, ubo = null) {
  return HEADER + CAMERA + spaceCode(manifest) + gridCode(manifest.sampler.occupancy.resolution) + policyCode(manifest, policyWidth, ubo);
}
