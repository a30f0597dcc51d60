// The GLSL every pass shares: the header, the full-screen triangle, the camera ray and its box, the grid
// lookup, and how a number becomes a literal. Every shader is generated from the bundle's manifest so
// that every size is a compile-time constant.
//
// The maths mirror the PyTorch renderer exactly (ppo_nerf.web.bundle builds the reference):
//   rays     pixel centres, OpenGL camera (+y up, looks down -z), slab test against the box, near >= 0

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

/** A float literal GLSL accepts (an integer needs its ".0"). */
export const glslFloat = (x) => {
  const s = Number(x).toPrecision(9);
  return s.includes(".") || s.includes("e") ? s : `${s}.0`;
};
export const ceil4 = (n) => Math.ceil(n / 4);

export const CAMERA = `
uniform vec3 uOrigin;
uniform mat3 uRot;       // camera-to-world rotation
uniform vec4 uIntr;      // fx, fy, cx, cy in pixels of the render target
uniform vec2 uSize;      // render target width, height
uniform vec3 uAabbMin;
uniform vec3 uAabbMax;
uniform float uRayScale; // pixels of the frame per fragment: the policy pass runs once per 1, 2 or 4 pixel block
uniform vec2 uJitter;    // sub-pixel offset of an accumulated frame (0 for the first, exact frame)

void cameraRay(out vec3 o, out vec3 d) {
  // x * 1.0 + 0.0 is x exactly: the exact frame keeps PyTorch's pixel centres
  float u = gl_FragCoord.x * uRayScale + uJitter.x;              // = column + 0.5
  float v = uSize.y - (gl_FragCoord.y * uRayScale + uJitter.y);  // = row from the top + 0.5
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

/** The first lines of every pass over a ray's bins (main() of the policy and marching passes): the ray o, d of
 * this fragment, its segment nf through the box and the bins' length, as PyTorch's bins `near + i * step`. */
export const RAY_BINS = `
  vec3 o, d;
  cameraRay(o, d);
  vec2 nf = intersectBox(o, d);
  float step = (nf.y - nf.x) / float(NBINS);`;

export function gridCode(res) {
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
