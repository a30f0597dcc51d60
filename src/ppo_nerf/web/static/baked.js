// The baked bundle's renderer (manifest kind "baked"): one RGBA8UI 3D texture of voxels (field.dims, over the
// occupied box field.box, not the whole scene box), and where the bundle has field.sheen a second one of each
// voxel's view-dependent term k; one marching pass with one texel fetch per sample (two where it is occupied:
// the colour rgb / 255 + k . d) and no field arithmetic. The march is src/ppo_nerf/web/baked_render.py's, line for
// line (that is the reference the browser is tested against): the lattice t_i = near + (i + 0.5) step, an
// occupied voxel composited with its alpha[a], an empty one (r = D) jumped past the box of voxels within D - 1.
// Same interface as renderer.js's Renderer, so the scheduler, budget, accumulation and heat map are shared.

import { compile, checkCapabilities, uniformBuffer, ViewerError } from "./gl.js";
import { CAMERA, FULLSCREEN_VS, glslFloat, HEADER } from "./glsl.js";
import { Renderer, setCameraUniforms } from "./renderer.js";

export const BAKED_KIND = "baked";

/** Fragment shader of the baked marching pass. */
export function bakedFS(manifest) {
  const s = manifest.sampler;
  const [NX, NY, NZ] = manifest.field.dims;
  const sheen = manifest.field.sheen !== undefined;
  const colour = sheen
    ? `uvec4 sh = texelFetch(uSheen, v.zyx, 0);
      vec3 rgb = clamp(vec3(texel.rgb) / 255.0 + dot((vec3(sh.xyz) - 128.0) / 127.0 * uSheenScale, dn), 0.0, 1.0);`
    : "vec3 rgb = vec3(texel.rgb) / 255.0;";
  return HEADER + "precision highp usampler3D;\n" + CAMERA + `
uniform usampler3D uVoxels;   // rgb colour, a = opacity code; a = 0: r = distance to an occupied voxel
uniform usampler3D uSheen;    // an occupied voxel's k: 128 + 127 k / uSheenScale (bundles with field.sheen)
uniform float uSheenScale;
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
    uvec4 texel = texelFetch(uVoxels, v.zyx, 0);   // flat index (i * ny + j) * nz + k, i along x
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

/** An RGBA8UI 3D texture of (nx, ny, nz, 4) bytes, i along x (so the texture's own x is k), nearest. */
function voxelTexture(gl, [NX, NY, NZ], bytes) {
  const tex = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_3D, tex);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage3D(gl.TEXTURE_3D, 0, gl.RGBA8UI, NZ, NY, NX, 0, gl.RGBA_INTEGER, gl.UNSIGNED_BYTE, bytes);
  for (const k of [gl.TEXTURE_MIN_FILTER, gl.TEXTURE_MAG_FILTER]) gl.texParameteri(gl.TEXTURE_3D, k, gl.NEAREST);
  return tex;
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
    this.voxelTex = voxelTexture(gl, f.dims, voxels);
    this.sheenTex = null;
    if (f.sheen !== undefined) {
      const sheen = tensors.raw(f.sheen);
      if (sheen.length !== NX * NY * NZ * 4) {
        throw new ViewerError(`tensor ${f.sheen}: ${sheen.length} bytes, not ${NX} x ${NY} x ${NZ} x 4`);
      }
      this.sheenTex = voxelTexture(gl, [NX, NY, NZ], sheen);
    }
    const alpha = tensors.raw(f.alpha);
    if (alpha.length !== 256) throw new ViewerError(`tensor ${f.alpha}: ${alpha.length} entries, not 256`);
    this.alphaUbo = uniformBuffer(gl, Float32Array.from(alpha));
    const fr = Math.fround;
    this.box = f.box; // the march runs in the grid's box, not the scene's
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
    if (this.sheenTex) {
      gl.activeTexture(gl.TEXTURE1);
      gl.bindTexture(gl.TEXTURE_3D, this.sheenTex);
      gl.uniform1i(u.uSheen, 1);
      gl.uniform1f(u.uSheenScale, this.manifest.field.sheen_scale);
      gl.activeTexture(gl.TEXTURE0);
    }
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.disable(gl.SCISSOR_TEST);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  dispose() {
    const gl = this.gl;
    gl.deleteTexture(this.voxelTex);
    if (this.sheenTex) gl.deleteTexture(this.sheenTex);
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
