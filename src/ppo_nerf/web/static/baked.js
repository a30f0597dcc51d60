// The baked bundle's renderer (manifest kind "baked"): one 3D texture of voxels (field.dims, over the occupied
// box field.box, not the whole scene box), RGBA8UI, or RGBA16UI where the bundle has field.sheen: each voxel's
// view-dependent term k in the high bytes (the colour rgb / 255 + k . d); one marching pass with one texel fetch
// per sample and no field arithmetic. The march is src/ppo_nerf/web/baked_render.py's, line for
// line (that is the reference the browser is tested against): the lattice t_i = near + (i + 0.5) step, an
// occupied voxel composited with its alpha[a], an empty one (r = D) jumped past the box of voxels within D - 1.
// Same interface as renderer.js's Renderer, so the scheduler, budget, accumulation and heat map are shared.

import { compile, checkCapabilities, uniformBuffer, ViewerError } from "./gl.js";
import { CAMERA, FULLSCREEN_VS, glslFloat, HEADER, spaceCode } from "./glsl.js";
import { Renderer, setCameraUniforms } from "./renderer.js";

export const BAKED_KIND = "baked";
const SKIP_TRIES = [1.0, 0.5]; // web/baked_render.py's

/** The texel of voxel v: a bundle with field.sheen packs the voxel (low bytes) and its sheen's codes (the high
 * bytes of r, g, b) into one RGBA16UI texel, so that the sheen costs no fetch of its own. */
function fetchCode(manifest) {
  if (manifest.field.sheen === undefined) return "uvec4 texel = texelFetch(uVoxels, v.zyx, 0);   // flat index (i * ny + j) * nz + k, i along x";
  return `uvec4 texel = texelFetch(uVoxels, v.zyx, 0);   // flat index (i * ny + j) * nz + k, i along x
    uvec3 sheenCode = texel.rgb >> 8u;
    texel.rgb &= uvec3(255u);`;
}

/** An occupied voxel's colour rgb from its texel, seen along the unit direction dn. */
function colourCode(manifest) {
  if (manifest.field.sheen === undefined) return "vec3 rgb = vec3(texel.rgb) / 255.0;";
  return "vec3 rgb = clamp(vec3(texel.rgb) / 255.0 + dot((vec3(sheenCode) - 128.0) / 127.0 * uSheenScale, dn), 0.0, 1.0);";
}

const TEXTURES = `
uniform usampler3D uVoxels;   // rgb colour, a = opacity code; a = 0: r = distance to an occupied voxel
uniform float uSheenScale;    // a sheen code c means k = (c - 128) / 127 uSheenScale (bundles with field.sheen)`;

/** Fragment shader of the baked marching pass. */
export function bakedFS(manifest) {
  if (manifest.scene.unbounded) return bakedUnboundedFS(manifest);
  const s = manifest.sampler;
  const [NX, NY, NZ] = manifest.field.dims;
  const colour = colourCode(manifest);
  return HEADER + "precision highp usampler3D;\n" + CAMERA + TEXTURES + `
layout(std140) uniform AlphaLut { vec4 uAlpha[64]; };
uniform vec3 uBackground;
uniform vec3 uExt;            // the grid box's sides
uniform vec3 uVoxel;          // a voxel's sides
uniform float uStep;
const ivec3 DIMS = ivec3(${NX}, ${NY}, ${NZ});
layout(location = 0) out vec4 oColor;
layout(location = 1) out vec4 oOpacity;
void main() {
  vec3 o, d;
  cameraRay(o, d);
  vec3 dn = normalize(d);
  vec2 nf = intersectBox(o, d);
  float near = nf.x;
  float far = nf.y;
  float T = 1.0;
  float opacity = 0.0;
  vec3 C = vec3(0.0);
  int n = 0;
  int i = 0;
  bool marching = far > near;
  for (int k = 0; k < ${s.max_steps} && marching; k++) {
    float t = near + (float(i) + 0.5) * uStep;
    if (!(t < far) || T < ${glslFloat(s.early_termination)}) break;
    vec3 u = clamp((o + d * t - uAabbMin) / uExt, 0.0, 1.0);
    ivec3 v = min(max(ivec3(floor(u * vec3(DIMS))), ivec3(0)), DIMS - 1);
    ${fetchCode(manifest)}
    n++;
    int q = int(texel.a);
    if (q > 0) {
      float alpha = uAlpha[q >> 2][q & 3];
      float w = T * alpha;
      ${colour}
      C += w * rgb;
      opacity += w;
      T *= 1.0 - alpha;
      i++;
    } else {
      float reach = float(int(texel.r) - 1);
      vec3 blo = uAabbMin + (vec3(v) - reach) * uVoxel;
      vec3 bhi = uAabbMin + (vec3(v) + 1.0 + reach) * uVoxel;
      vec3 bound = mix(blo, bhi, greaterThan(d, vec3(0.0)));
      vec3 ex = (bound - o) / d;
      ex = mix(ex, vec3(1e30), lessThan(abs(d), vec3(1e-12)));
      float te = min(min(ex.x, ex.y), ex.z);
      int jump = int(ceil(min((te - near) / uStep - 0.5, 1e7)));
      i = max(i + 1, jump);
    }
  }
  C += (1.0 - opacity) * uBackground;
  oColor = vec4(clamp(C, 0.0, 1.0), float(min(n, 255)) / 255.0);
  oOpacity = vec4(clamp(opacity, 0.0, 1.0), 0.0, 0.0, 1.0);
}
`;
}

/** An integer RGBA 3D texture of (nx, ny, nz, 4) values, i along x (so the texture's own x is k), nearest. */
function voxelTexture(gl, [NX, NY, NZ], values, format, type) {
  const tex = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_3D, tex);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage3D(gl.TEXTURE_3D, 0, format, NZ, NY, NX, 0, gl.RGBA_INTEGER, type, values);
  for (const k of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_3D, k, gl.NEAREST);
  return tex;
}

/** The unbounded march (web/baked_render.py's march_unbounded): the contracted layout's bins of glsl.js at
 * equal steps of s, each sample at the middle of its interval, the voxel of the contracted lattice it falls in;
 * an empty one (or one outside the grid's box) skips the first of SKIP_TRIES' fractions of its free distance,
 * at the point's speed, whose landing sample still lies within the free voxels (else one step). */
function bakedUnboundedFS(manifest) {
  const s = manifest.sampler;
  const f = manifest.field;
  const [NX, NY, NZ] = f.dims;
  const fr = Math.fround;
  const R = f.resolution;
  const half = Math.max(...manifest.scene.aabb[0].map((v, a) => fr(fr(0.5) * fr(fr(manifest.scene.aabb[1][a]) - fr(v)))));
  return HEADER + "precision highp usampler3D;\n" + CAMERA + TEXTURES + spaceCode(manifest) + `
layout(std140) uniform AlphaLut { vec4 uAlpha[64]; };  // each code's optical thickness over its voxel
uniform vec3 uBackground;
uniform float uStep;
const ivec3 DIMS = ivec3(${NX}, ${NY}, ${NZ});
const ivec3 FIRST = ivec3(${f.first.join(", ")});
const int RES = ${R};
const float VOXEL_LENGTH = ${glslFloat(fr(half * 4.0 / R))};  // half * 4 / resolution: the inner box's voxel
const float SKIP_TRIES[${SKIP_TRIES.length}] = float[](${SKIP_TRIES.map(glslFloat).join(", ")});
layout(location = 0) out vec4 oColor;
layout(location = 1) out vec4 oOpacity;
// the voxel on the whole lattice of sample i's midpoint, and its interval [t0, t1]
ivec3 latticeAt(Bins b, vec3 o, vec3 d, int i, out float t0, out float t1) {
  float s0 = float(i) * uStep;
  t0 = edgeAt(b, s0);
  t1 = edgeAt(b, s0 + uStep);
  vec3 x = o + d * (0.5 * (t0 + t1));
  return clamp(ivec3(floor(sceneUnit(x) * float(RES))), ivec3(0), ivec3(RES - 1));
}
void main() {
  vec3 o, d;
  cameraRay(o, d);   // d is of unit length
  vec3 dn = d;
  Bins b = rayBins(o, d);
  float span = b.sBefore + b.sInside + (b.far - b.tout) / HALF / (1.0 + (b.far - b.tout) / HALF);
  float T = 1.0;
  float opacity = 0.0;
  vec3 C = vec3(0.0);
  int n = 0;
  int i = 0;
  for (int k = 0; k < ${s.max_steps}; k++) {
    float s0 = float(i) * uStep;
    if (!(s0 < span) || T < ${glslFloat(s.early_termination)}) break;
    float t0, t1;
    ivec3 g = latticeAt(b, o, d, i, t0, t1);
    ivec3 v = g - FIRST;
    bool inside = all(greaterThanEqual(v, ivec3(0))) && all(lessThan(v, DIMS));
    int q = 0;
    int freeVoxels = 0;
    if (inside) {
      ${fetchCode(manifest)}
      n++;
      q = int(texel.a);
      if (q > 0) {
        vec3 m3 = abs(4.0 * ((vec3(g) + 0.5) / float(RES)) - 2.0);
        float m = clamp(max(max(m3.x, m3.y), m3.z), 1.0, ${glslFloat(fr(2.0 - 1e-6))});
        float nn = 1.0 / (2.0 - m);
        float h = VOXEL_LENGTH * nn * nn;
        float alpha = 1.0 - exp(-uAlpha[q >> 2][q & 3] * (t1 - t0) / h);
        float w = T * alpha;
        ${colourCode(manifest)}
        C += w * rgb;
        opacity += w;
        T *= 1.0 - alpha;
        i++;
        continue;
      }
      freeVoxels = int(texel.r);
    } else {
      ivec3 out3 = max(-v, v - (DIMS - 1));
      freeVoxels = max(max(out3.x, out3.y), out3.z);
    }
    vec3 e = abs(sceneUnit(o + d * t1) - sceneUnit(o + d * t0));
    float moved = max(max(max(e.x, e.y), e.z), 1e-12);
    int ahead = 1;
    for (int j = 0; j < ${SKIP_TRIES.length}; j++) {
      int a = int(floor(min(SKIP_TRIES[j] * float(freeVoxels - 1) / float(RES) / moved, ${glslFloat(s.max_steps)})));
      float u0, u1;
      ivec3 dg = abs(latticeAt(b, o, d, i + a, u0, u1) - g);
      if (max(max(dg.x, dg.y), dg.z) <= freeVoxels - 1) { ahead = a; break; }
    }
    i = max(i + 1, i + ahead);
  }
  C += (1.0 - opacity) * uBackground;
  oColor = vec4(clamp(C, 0.0, 1.0), float(min(n, 255)) / 255.0);
  oOpacity = vec4(clamp(opacity, 0.0, 1.0), 0.0, 0.0, 1.0);
}
`;
}

export class BakedRenderer {
  constructor(gl, manifest, tensors) {
    this.gl = gl;
    this.manifest = manifest;
    this.modes = manifest.sampler.modes;
    this.policyWeights = null;
    this.programs = {};
    const f = manifest.field;
    if (!Array.isArray(f.dims)) throw new ViewerError("manifest.json: a baked bundle of the first layout (no field.dims); export it again");
    const [NX, NY, NZ] = f.dims;
    checkCapabilities(gl, { textureSize: 1, uniformBlockBytes: 1024, uniformBlocks: 1, texture3d: Math.max(NX, NY, NZ) });
    const voxels = tensors.raw(f.voxels);
    if (voxels.length !== NX * NY * NZ * 4) {
      throw new ViewerError(`tensor ${f.voxels}: ${voxels.length} bytes, not ${NX} x ${NY} x ${NZ} x 4`);
    }
    if (f.sheen === undefined) {
      this.voxelTex = voxelTexture(gl, f.dims, voxels, gl.RGBA8UI, gl.UNSIGNED_BYTE);
    } else {
      const sheen = tensors.raw(f.sheen);
      if (sheen.length !== NX * NY * NZ * 4) {
        throw new ViewerError(`tensor ${f.sheen}: ${sheen.length} bytes, not ${NX} x ${NY} x ${NZ} x 4`);
      }
      const packed = new Uint16Array(voxels.length);
      for (let j = 0; j < packed.length; j++) packed[j] = voxels[j] | (sheen[j] << 8); // a's high byte: 0
      this.voxelTex = voxelTexture(gl, f.dims, packed, gl.RGBA16UI, gl.UNSIGNED_SHORT);
    }
    const table = manifest.scene.unbounded ? f.thickness : f.alpha; // per code: opacity over a step, or thickness
    const alpha = tensors.raw(table);
    if (alpha.length !== 256) throw new ViewerError(`tensor ${table}: ${alpha.length} entries, not 256`);
    this.alphaUbo = uniformBuffer(gl, Float32Array.from(alpha));
    const fr = Math.fround;
    // the march runs in the grid's box, not the scene's; an unbounded one through all of space, from the rays'
    // segments against the scene's inner box
    this.box = manifest.scene.unbounded ? manifest.scene.aabb : f.box;
    const [lo, hi] = this.box;
    this.ext = lo.map((v, a) => fr(fr(hi[a]) - fr(v)));
    this.voxel = this.ext.map((e, a) => fr(e / f.dims[a])); // as PyTorch: (hi - lo) / dims in float32
    this.vao = gl.createVertexArray();
  }

  program(mode) {
    if (!this.modes.includes(mode)) throw new ViewerError(`sampler ${mode} is not in this bundle (${this.modes.join(", ")})`);
    if (!this.programs[mode]) {
      const gl = this.gl;
      const march = compile(gl, FULLSCREEN_VS, bakedFS(this.manifest), "baked marching pass");
      gl.uniformBlockBinding(march.program, gl.getUniformBlockIndex(march.program, "AlphaLut"), 0);
      this.programs[mode] = { march };
    }
    return this.programs[mode];
  }

  /** One scissored draw of the marching pass over the rectangle d of pixels (d.pass is always "march"). */
  draw(d, cam, mode, targets, opts) {
    const gl = this.gl;
    const { march } = this.program(mode);
    const u = march.uniforms;
    gl.bindVertexArray(this.vao);
    gl.disable(gl.BLEND);
    gl.enable(gl.SCISSOR_TEST);
    gl.scissor(d.x, d.y, d.w, d.h);
    gl.bindFramebuffer(gl.FRAMEBUFFER, targets.work.fb);
    gl.viewport(0, 0, cam.width, cam.height);
    gl.useProgram(march.program);
    setCameraUniforms(gl, u, cam, this.box, 1, opts.jitter);
    gl.uniform3fv(u.uExt, this.ext);
    gl.uniform3fv(u.uVoxel, this.voxel);
    gl.uniform1f(u.uStep, this.manifest.sampler.step);
    const bg = this.manifest.scene.background;
    gl.uniform3f(u.uBackground, bg[0], bg[1], bg[2]);
    gl.bindBufferBase(gl.UNIFORM_BUFFER, 0, this.alphaUbo);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_3D, this.voxelTex);
    gl.uniform1i(u.uVoxels, 0);
    if (this.manifest.field.sheen !== undefined) gl.uniform1f(u.uSheenScale, this.manifest.field.sheen_scale);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.disable(gl.SCISSOR_TEST);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  dispose() {
    const gl = this.gl;
    gl.deleteTexture(this.voxelTex);
    gl.deleteBuffer(this.alphaUbo);
    for (const p of Object.values(this.programs)) gl.deleteProgram(p.march.program);
    gl.deleteVertexArray(this.vao);
    this.programs = {};
  }
}

/** The renderer the manifest's kind asks for: a baked grid, or the neural field (no kind: bundles before it). */
/** Throws where the manifest's bundle kind is not one this viewer reads (before anything else of it is read). */
export function checkKind(manifest) {
  if (manifest.kind !== undefined && manifest.kind !== "neural" && manifest.kind !== BAKED_KIND) {
    throw new ViewerError(`manifest.json: bundle kind ${manifest.kind} is not one this viewer reads (neural, baked)`);
  }
}

export function makeRenderer(gl, manifest, tensors, options) {
  checkKind(manifest);
  if (manifest.kind === BAKED_KIND) return new BakedRenderer(gl, manifest, tensors);
  return new Renderer(gl, manifest, tensors, options);
}
