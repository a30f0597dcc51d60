// The GLSL every pass shares: the header, the full-screen triangle, the camera ray and its box, the grid
// lookup, and how a number becomes a literal. Every shader is generated from the bundle's manifest so
// that every size is a compile-time constant.
//
// The maths mirror the PyTorch renderer exactly (ppo_nerf.web.bundle builds the reference):
//   rays     pixel centres, OpenGL camera (+y up, looks down -z), slab test against the box, near >= 0
//   space    the box, or (an unbounded scene) the box as the unit of the contraction, rays out to the far
//            plane and bins equal in the contracted layout's measure (ppo_nerf/space.py)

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
 * this fragment and its bins; binAt(bins, i) is interval i's (start, end), as PyTorch's uniform_bins. */
export const RAY_BINS = `
  vec3 o, d;
  cameraRay(o, d);
  Bins bins = rayBins(o, d);`;

/** The scene's space (ppo_nerf/space.py): sceneUnit(x), a world point's coordinates in the grids' [0, 1]^3, and
 * the bins of a ray. Bounded: n_bins equal intervals through the box. Unbounded: out to the far plane, equal steps
 * of s, where s runs 1 - 1/(1 + u) over the distance u (in half-sizes) before the box, linearly through it and
 * 1 - 1/(1 + u) after it; the contraction in the max norm maps space into [-2, 2]^3. */
export function spaceCode(manifest) {
  const K = manifest.sampler.n_bins;
  const sc = manifest.scene;
  if (!sc.unbounded) {
    return `
struct Bins { float near; float far; float step; };
Bins rayBins(vec3 o, vec3 d) {
  vec2 nf = intersectBox(o, d);
  return Bins(nf.x, nf.y, (nf.y - nf.x) / ${glslFloat(K)});
}
vec2 binAt(Bins b, int i) {
  float t0 = b.near + float(i) * b.step;
  return vec2(max(t0, b.near), min(t0 + b.step, b.far));
}
vec3 sceneUnit(vec3 x) { return clamp((x - uAabbMin) / (uAabbMax - uAabbMin), 0.0, 1.0); }
`;
  }
  const [lo, hi] = sc.aabb;
  const fr = Math.fround;
  // as PyTorch computes them in float32: the centre and the largest half-side
  const centre = lo.map((v, a) => fr(fr(0.5) * fr(fr(v) + fr(hi[a]))));
  const half = Math.max(...lo.map((v, a) => fr(fr(0.5) * fr(fr(hi[a]) - fr(v)))));
  return `
const vec3 CENTRE = vec3(${centre.map(glslFloat).join(", ")});
const float HALF = ${glslFloat(half)};
const float FAR_T = ${glslFloat(fr(sc.far_plane * half))};
struct Bins { float near; float far; float tin; float tout; float sBefore; float sInside; float ds; };
Bins rayBins(vec3 o, vec3 d) {
  vec2 io = intersectBox(o, d);  // the inner box
  float near = 0.0;
  float far = near + FAR_T;
  // a ray that misses the box passes it at its closest approach
  float tin = io.y > io.x ? io.x : min(max(dot(CENTRE - o, d), 0.0), far);
  float tout = io.y > io.x ? io.y : tin;
  float before = (tin - near) / HALF;
  float after = (far - tout) / HALF;
  float sb = before / (1.0 + before);
  float si = (tout - tin) / HALF;
  float span = sb + si + after / (1.0 + after);
  return Bins(near, far, tin, tout, sb, si, span / ${glslFloat(K)});
}
float edgeAt(Bins b, float s) {
  float t;
  if (s < b.sBefore) {
    float back = clamp(b.sBefore - s, 0.0, 0.99999988);
    t = b.tin - HALF * back / (1.0 - back);
  } else if (s <= b.sBefore + b.sInside) {
    t = b.tin + HALF * (s - b.sBefore);
  } else {
    float ahead = clamp(s - b.sBefore - b.sInside, 0.0, 0.99999988);
    t = b.tout + HALF * ahead / (1.0 - ahead);
  }
  return clamp(t, b.near, b.far);
}
vec2 binAt(Bins b, int i) { return vec2(edgeAt(b, float(i) * b.ds), edgeAt(b, float(i + 1) * b.ds)); }
vec3 sceneUnit(vec3 x) {
  vec3 xn = (x - CENTRE) / HALF;
  float n = max(max(abs(xn.x), abs(xn.y)), abs(xn.z));
  vec3 y = n <= 1.0 ? xn : (2.0 - 1.0 / n) * xn / n;
  return clamp((y + 2.0) / 4.0, 0.0, 1.0);
}
`;
}

export function gridCode(res) {
  return `
uniform sampler3D uGrid;  // RG8: r = occupied bit, g = EMA opacity (0..1)
const int GRID_RES = ${res};
vec2 gridAt(vec3 x) {
  vec3 u = sceneUnit(x);
  ivec3 ijk = clamp(ivec3(u * float(GRID_RES)), ivec3(0), ivec3(GRID_RES - 1));
  return texelFetch(uGrid, ijk.zyx, 0).rg;   // flat index (i * r + j) * r + k, i along x
}
`;
}
