// The marching, accumulation and display passes of a frame. The field the marching pass evaluates is in field.js,
// the policy pass that selects the PPO mode's intervals in policy.js, what every pass shares in glsl.js.
//
// The maths mirror the PyTorch renderer exactly (ppo_nerf.web.bundle builds the reference):
//   bins     n_bins uniform intervals over [near, far], evaluated at their midpoints
//   render   front-to-back alpha compositing; occupancy and PPO modes stop below the transmittance
//            threshold (early termination); samples per pixel go to the colour target's alpha.

import { fieldCode, shCode } from "./field.js";
import { CAMERA, RAY_BINS, spaceCode, glslFloat, gridCode, HEADER } from "./glsl.js";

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
    // the neighbours' intervals lie on other rays: on this one, keep those in occupied cells only, as the policy
    // pass's own gate does (an empty cell's density is what the grid exists to skip)
    gather = `
  uint words[8];
  maskAt(ivec2(gl_FragCoord.xy), words);
  if (uDilate > 0) {
    for (int i = 0; i < NBINS; i++) {
      uint bit = 1u << uint(i & 31);
      if ((words[i >> 5] & bit) == 0u) continue;
      vec2 tt = binAt(bins, i);
      float t0 = tt.x;
      float t1 = tt.y;
      if (!(t1 > t0) ${s.ppo.occupancy_gate ? "|| gridAt(o + d * (0.5 * (t0 + t1))).r < 0.5" : ""}) words[i >> 5] &= ~bit;
    }
  }`;
  } else if (mode === "occupancy") {
    gather = `
  uint words[8] = uint[8](0u, 0u, 0u, 0u, 0u, 0u, 0u, 0u);
  for (int i = 0; i < NBINS; i++) {
    vec2 tt = binAt(bins, i);
    float t0 = tt.x;
    float t1 = tt.y;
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
  return HEADER + CAMERA + spaceCode(manifest) + (mode !== "uniform" ? gridCode(s.occupancy.resolution) : "") +
    shCode(manifest.field.sh_degree) + fieldCode(manifest, hashWidth) + `
uniform vec3 uBackground;
${mode === "ppo" ? maskCode(words) : ""}
const int NBINS = ${K};
layout(location = 0) out vec4 oColor;
layout(location = 1) out vec4 oOpacity;
void main() {${RAY_BINS}
  float sh[${Math.max(manifest.field.sh_degree ** 2, 1)}];
  shEncode(d, sh);${gather}
  float T = 1.0;
  float opacity = 0.0;
  vec3 C = vec3(0.0);
  int n = 0;${loopHead}
    vec2 tt = binAt(bins, i);
    float t0 = tt.x;
    float t1 = tt.y;
    if (!(t1 > t0)) continue;
${ert ? `    if (T < ${glslFloat(s.early_termination)}) break;` : ""}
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
  // the opacity lets a transparent canvas show the page where the scene shows its background
  oOpacity = vec4(clamp(opacity, 0.0, 1.0), 0.0, 0.0, 1.0);
}
`;
}

/** The PPO mask of a pixel. With the policy run once per block of uMaskBlock^2 pixels, a pixel's own block's mask
 * misses what its ray meets and the block's centre ray does not (silhouettes, depth steps): uDilate 1 ORs the
 * 3x3 blocks around it, 2 also widens every selected run by one interval each way (bins of neighbouring rays
 * start at other depths). The marching pass then drops what this pixel's own grid cells exclude. */
function maskCode(words) {
  return `
uniform usampler2D uMask0;
uniform usampler2D uMask1;
uniform int uMaskBlock;
uniform ivec2 uMaskSize;
uniform int uDilate;
void maskAt(ivec2 px, out uint w[8]) {
  ivec2 q = px / uMaskBlock;
  uvec4 m0 = texelFetch(uMask0, q, 0);
  uvec4 m1 = texelFetch(uMask1, q, 0);
  if (uDilate > 0) {
    for (int dy = -1; dy <= 1; dy++) {
      for (int dx = -1; dx <= 1; dx++) {
        ivec2 r = clamp(q + ivec2(dx, dy), ivec2(0), uMaskSize - 1);
        m0 |= texelFetch(uMask0, r, 0);
        m1 |= texelFetch(uMask1, r, 0);
      }
    }
  }
  w = uint[8](m0.x, m0.y, m0.z, m0.w, m1.x, m1.y, m1.z, m1.w);
  if (uDilate > 1) {
    uint src[8] = w;
    for (int i = 0; i < ${words}; i++) {
      uint below = i > 0 ? src[i - 1] >> 31 : 0u;
      uint above = i < ${words - 1} ? src[i + 1] << 31 : 0u;
      w[i] = src[i] | (src[i] << 1) | below | (src[i] >> 1) | above;
    }
  }
}
`;
}

/** Accumulation pass: the running mean of the frames of one still camera (jittered after the first), in float where
 * the GPU renders to float. The first frame is copied as it is, so a single frame stays bit-exact. Writes the
 * mean (rgb, opacity) and an RGBA8 copy (mean rgb, the last frame's samples per pixel) that snapshots read. */
export const ACCUMULATE_FS = HEADER + `
uniform sampler2D uColor;    // the frame: rgb on the background, samples per pixel / 255
uniform sampler2D uOpacity;
uniform sampler2D uPrev;     // the mean so far
uniform float uWeight;       // 1 / frames so far, this one included
layout(location = 0) out vec4 oMean;
layout(location = 1) out vec4 oShown;
void main() {
  ivec2 p = ivec2(gl_FragCoord.xy);
  vec4 c = texelFetch(uColor, p, 0);
  vec4 cur = vec4(c.rgb, texelFetch(uOpacity, p, 0).r);
  bool first = uWeight >= 1.0;
  vec4 mean = first ? cur : mix(texelFetch(uPrev, p, 0), cur, uWeight);
  oMean = mean;
  oShown = vec4(first ? c.rgb : mean.rgb, c.a);
}
`;

/** Display pass: the accumulated frame (nearest-neighbour upscaled from its part of the targets) or its
 * samples-per-pixel heat map. Transparent: premultiplied colour without the scene's background, so the
 * page behind the canvas shows where the scene is empty. */
export const DISPLAY_FS = HEADER + `
uniform sampler2D uMean;
uniform sampler2D uShown;
uniform ivec2 uFrame;        // the frame's size within the targets
uniform vec2 uCanvas;
uniform int uHeat;
uniform int uTransparent;
uniform vec3 uBackground;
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
  vec2 uv = gl_FragCoord.xy / uCanvas;
  ivec2 p = clamp(ivec2(uv * vec2(uFrame)), ivec2(0), uFrame - 1);
  vec4 m = texelFetch(uMean, p, 0);
  if (uHeat == 1) {
    float spp = texelFetch(uShown, p, 0).a * 255.0;
    oColor = vec4(spp < 0.5 ? vec3(0.0) : turbo(log(1.0 + spp) / log(1.0 + uMaxSpp)), 1.0);
  } else if (uTransparent == 1) {
    oColor = vec4(max(m.rgb - (1.0 - m.a) * uBackground, 0.0), m.a);
  } else {
    oColor = vec4(m.rgb, 1.0);
  }
}
`;
