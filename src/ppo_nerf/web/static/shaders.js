// The marching pass and the display pass of a frame. The field the marching pass evaluates is in field.js,
// the policy pass that selects the PPO mode's intervals in policy.js, what every pass shares in glsl.js.
//
// The maths mirror the PyTorch renderer exactly (ppo_nerf.web.bundle builds the reference):
//   bins     n_bins uniform intervals over [near, far], evaluated at their midpoints
//   render   front-to-back alpha compositing; occupancy and PPO modes stop below the transmittance
//            threshold (early termination); samples per pixel go to the colour target's alpha.

import { fieldCode, shCode } from "./field.js";
import { CAMERA, glslFloat, gridCode, HEADER } from "./glsl.js";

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
