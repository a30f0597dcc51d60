// The WebGL2 renderer: the GPU resources of one bundle and the draws that make a frame.
//
//   ppo:        policy pass (per pixel, or per 2x2 / 4x4 block: state -> actor MLP -> 192-bit mask in two
//               RGBA32UI targets) -> marching pass over the selected intervals only, with early termination
//   occupancy:  marching pass that skips intervals in empty grid cells, with early termination
//   uniform:    marching pass over every interval
// A frame is drawn as scissored tiles of each pass (scheduler.js decides how many per animation frame), into
// the canvas's targets (targets.js): colour + samples per pixel in RGBA8, opacity in R8.

import { fieldLayout } from "./field.js";
import { compile, checkCapabilities, texture2D, texture3D, uniformBuffer, ViewerError } from "./gl.js";
import { FULLSCREEN_VS } from "./glsl.js";
import { policyBlocks, policyFS, policyLayout } from "./policy.js";
import { marchFS } from "./shaders.js";

const pow2AtLeast = (n) => 2 ** Math.ceil(Math.log2(Math.max(n, 1)));

/** Mat4 tiles of a (out, in) row-major weight, skipping the first `skip` input columns. */
function tiles(W, out, inp, skip = 0) {
  const inUsed = inp - skip;
  const out4 = Math.ceil(out / 4);
  const in4 = Math.ceil(inUsed / 4);
  const buf = new Float32Array(out4 * in4 * 16);
  for (let o = 0; o < out4; o++) {
    for (let i = 0; i < in4; i++) {
      const base = (o * in4 + i) * 16;
      for (let c = 0; c < 4; c++) {
        for (let r = 0; r < 4; r++) {
          const row = o * 4 + r;
          const col = i * 4 + c;
          if (row < out && col < inUsed) buf[base + c * 4 + r] = W[row * inp + skip + col];
        }
      }
    }
  }
  return buf;
}

/** The camera uniforms every marching pass reads (glsl.js CAMERA): origin, rotation, intrinsics,
 * size, the ray scale of a block pass, the sub-pixel jitter and the scene box. */
export function setCameraUniforms(gl, u, cam, aabb, rayScale, jitter) {
  gl.uniform1f(u.uRayScale, rayScale);
  gl.uniform2f(u.uJitter, jitter[0], jitter[1]);
  const m = cam.c2w; // row-major 4x4
  gl.uniform3f(u.uOrigin, m[3], m[7], m[11]);
  gl.uniformMatrix3fv(u.uRot, false, [m[0], m[4], m[8], m[1], m[5], m[9], m[2], m[6], m[10]]);
  gl.uniform4f(u.uIntr, cam.fx, cam.fy, cam.cx, cam.cy);
  gl.uniform2f(u.uSize, cam.width, cam.height);
  const [lo, hi] = aabb;
  gl.uniform3f(u.uAabbMin, lo[0], lo[1], lo[2]);
  gl.uniform3f(u.uAabbMax, hi[0], hi[1], hi[2]);
}

export class Renderer {
  /** options.policyWeights: "auto" (uniform blocks where they fit, else a texture), "uniform" or "texture". */
  constructor(gl, manifest, tensors, options = {}) {
    this.gl = gl;
    this.manifest = manifest;
    this.modes = manifest.sampler.modes;
    this.programs = {};
    this.bias0 = { c2w: null, value: null }; // the policy's first bias, folded for the last camera's origin
    const maxTex = gl.getParameter(gl.MAX_TEXTURE_SIZE);
    this.hashWidth = Math.min(4096, 2 ** Math.floor(Math.log2(maxTex)));
    const hashHeight = Math.ceil(manifest.field.grid.n_rows / this.hashWidth);
    const fl = fieldLayout(manifest);
    this.checkSupport(fl, hashHeight);
    this.uploadHashTable(tensors, hashHeight);
    this.uploadFieldMlps(tensors, fl);
    this.uploadGrid(tensors);
    this.uploadPolicy(tensors, options.policyWeights ?? "auto");
    this.policyWeights = this.policyUbo ? "uniform" : this.policyTex ? "texture" : null;
    this.vao = gl.createVertexArray();
  }

  /** Refuses, before anything is uploaded, a bundle this GPU or this viewer cannot show, saying why. */
  checkSupport(fl, hashHeight) {
    const gl = this.gl;
    const blockBytes = Math.max(...fl.layers.map((L) => L.out4 * L.in4 * 64), fl.nBias4 * 16);
    checkCapabilities(gl, { textureSize: Math.max(hashHeight, this.hashWidth), uniformBlockBytes: blockBytes,
      uniformBlocks: fl.layers.length + 1, texture3d: this.manifest.sampler.occupancy?.resolution });
    if (this.manifest.sampler.n_bins > 255) throw new ViewerError("bundles with more than 255 bins per ray are not supported");
  }

  /** Sets this.hashTex. One table row (F halves) per texel, so one fetch reads a corner's features as exported
   * (float16, no decoding); a power-of-two width lets the shader split the row index with a mask and a shift. */
  uploadHashTable(tensors, hashHeight) {
    const gl = this.gl;
    const grid = this.manifest.field.grid;
    const F = grid.n_features_per_level;
    const fmt = { 1: [gl.R16F, gl.RED], 2: [gl.RG16F, gl.RG], 4: [gl.RGBA16F, gl.RGBA] }[F];
    if (!fmt) throw new ViewerError(`hash grids with ${F} features per level are not supported`);
    const table = new Uint16Array(this.hashWidth * hashHeight * F); // the last texture row padded with zeros
    table.set(tensors.raw(grid.table));
    this.hashTex = texture2D(gl, fmt[0], fmt[1], gl.HALF_FLOAT, this.hashWidth, hashHeight, table);
  }

  /** Sets this.fieldBlocks. Every pixel reads the same weight at the same time, a broadcast from uniform memory;
   * one std140 block of mat4 tiles per weight matrix keeps a 64-wide layer within WebGL2's guaranteed 16 KiB
   * (checkSupport checks this GPU's limit), and the biases of every layer share one block. */
  uploadFieldMlps(tensors, fl) {
    const gl = this.gl;
    this.fieldBlocks = [];
    const bias = new Float32Array(fl.nBias4 * 4);
    for (const L of fl.layers) {
      this.fieldBlocks.push({ name: L.block, buffer: uniformBuffer(gl, tiles(tensors.float(`${L.name}.weight`), L.out, L.in)) });
      bias.set(tensors.float(`${L.name}.bias`), L.biasOffset * 4);
    }
    this.fieldBlocks.push({ name: "Biases", buffer: uniformBuffer(gl, bias) });
  }

  /** Sets this.gridTex (where the bundle has a grid). An RG8 3D texture, r = occupied bit, g = opacity (the
   * bit again where the bundle has no opacities): one texelFetch at a cell's ijk gives both what the
   * occupancy gather and the policy's state read, where the exported bitfield would need bit arithmetic. */
  uploadGrid(tensors) {
    const occ = this.manifest.sampler.occupancy;
    if (!occ) return;
    const gl = this.gl;
    const n = occ.resolution ** 3;
    const bits = tensors.raw(occ.occupied);
    const alpha = occ.alpha ? tensors.raw(occ.alpha) : null;
    const data = new Uint8Array(2 * n);
    for (let c = 0; c < n; c++) {
      const b = (bits[c >> 3] >> (c & 7)) & 1;
      data[2 * c] = b * 255;
      data[2 * c + 1] = alpha ? alpha[c] : b * 255;
    }
    this.gridTex = texture3D(gl, gl.RG8, gl.RG, gl.UNSIGNED_BYTE, occ.resolution, data);
  }

  /** Sets this.policyFirst, and this.policyUbo + policyBuffers + policyBias or this.policyWidth + policyTex (PPO
   * bundles only). Mat4 tiles in uniform blocks where the GPU's limits take them (the broadcast again),
   * else in an RGBA32F texture any WebGL2 GPU can hold (tiles of 4 texels, then the biases). The first
   * layer's weights stay on the CPU as well: its origin columns are folded into its bias once per frame. */
  uploadPolicy(tensors, want) {
    if (!this.manifest.sampler.ppo) return;
    const gl = this.gl;
    const pl = policyLayout(this.manifest);
    const weights = pl.layers.map((L) => tensors.float(`${L.name}.weight`));
    const biases = pl.layers.map((L) => tensors.float(`${L.name}.bias`));
    const tiled = pl.layers.map((L, li) => tiles(weights[li], L.out, L.in + L.skip, L.skip));
    const L0 = pl.layers[0];
    this.policyFirst = { W: weights[0], b: biases[0], out: L0.out, inp: L0.in + L0.skip, nPos: pl.nPos, out4: L0.out4 };
    this.policyUbo = want === "texture" ? null
      : policyBlocks(this.manifest, gl.getParameter(gl.MAX_UNIFORM_BLOCK_SIZE), gl.getParameter(gl.MAX_FRAGMENT_UNIFORM_BLOCKS));
    if (want === "uniform" && !this.policyUbo) throw new ViewerError("the policy does not fit this GPU's uniform blocks");
    if (this.policyUbo) {
      const U = this.policyUbo;
      this.policyBuffers = U.blocks.map((b) => {
        const in4 = U.layers[b.layer].in4;
        return uniformBuffer(gl, tiled[b.layer].subarray(b.o0 * in4 * 16, b.o1 * in4 * 16));
      });
      this.policyBias = new Float32Array(Math.max(U.nBias4, 1) * 4);
      U.layers.forEach((L, li) => { if (L.biasVec !== undefined) this.policyBias.set(biases[li], L.biasVec * 4); });
    } else {
      this.policyWidth = Math.min(4096, pow2AtLeast(Math.sqrt(pl.texels)));
      const h = Math.ceil(pl.texels / this.policyWidth);
      const data = new Float32Array(this.policyWidth * h * 4);
      pl.layers.forEach((L, li) => {
        data.set(tiled[li], L.tile * 16);
        if (li > 0) data.set(biases[li], L.bias * 4);
      });
      this.policyTex = texture2D(gl, gl.RGBA32F, gl.RGBA, gl.FLOAT, this.policyWidth, h, data);
    }
  }

  program(mode) {
    if (!this.modes.includes(mode)) throw new ViewerError(`sampler ${mode} is not in this bundle (${this.modes.join(", ")})`);
    if (!this.programs[mode]) {
      const gl = this.gl;
      const march = compile(gl, FULLSCREEN_VS, marchFS(this.manifest, mode, this.hashWidth), `${mode} marching pass`);
      this.fieldBlocks.forEach((blk, i) => {
        const idx = gl.getUniformBlockIndex(march.program, blk.name);
        if (idx !== gl.INVALID_INDEX) gl.uniformBlockBinding(march.program, idx, i);
      });
      const policy = mode === "ppo" ? compile(gl, FULLSCREEN_VS, policyFS(this.manifest, this.policyWidth, this.policyUbo), "policy pass") : null;
      if (policy && this.policyUbo) {
        this.policyUbo.blocks.forEach((b, i) => gl.uniformBlockBinding(policy.program, gl.getUniformBlockIndex(policy.program, b.name), i));
      }
      this.programs[mode] = { march, policy };
    }
    return this.programs[mode];
  }

  setCamera(u, cam, rayScale, jitter) {
    setCameraUniforms(this.gl, u, cam, this.manifest.scene.aabb, rayScale, jitter);
  }

  /** First policy layer's bias plus its origin columns times Fourier(origin), as the PyTorch float32 path. */
  policyBias0(c2w) {
    if (this.bias0.c2w === c2w) return this.bias0.value; // every tile of a frame shares its camera
    const p = this.manifest.sampler.ppo;
    const P = this.policyFirst;
    const fr = Math.fround;
    const o = [c2w[3], c2w[7], c2w[11]].map((v, a) => fr(fr(fr(v) - fr(p.centre[a])) / fr(p.half_extent)));
    const feat = [...o];
    for (let k = 0; k < p.pos_freqs; k++) {
      const freq = fr(fr(2 ** k) * fr(Math.PI));
      const ang = o.map((x) => fr(x * freq));
      feat.push(...ang.map(Math.sin), ...ang.map(Math.cos));
    }
    const out = new Float32Array(P.out4 * 4);
    for (let r = 0; r < P.out; r++) {
      let acc = P.b[r];
      for (let c = 0; c < P.nPos; c++) acc += P.W[r * P.inp + c] * fr(feat[c]);
      out[r] = acc;
    }
    this.bias0 = { c2w, value: out };
    return out;
  }

  bindField(march, cam, targets, opts) {
    const gl = this.gl;
    const u = march.uniforms;
    gl.useProgram(march.program);
    this.setCamera(u, cam, 1, opts.jitter);
    const bg = this.manifest.scene.background;
    gl.uniform3f(u.uBackground, bg[0], bg[1], bg[2]);
    this.fieldBlocks.forEach((blk, i) => gl.bindBufferBase(gl.UNIFORM_BUFFER, i, blk.buffer));
    let unit = 0;
    const bindTex = (name, target, tex) => {
      if (u[name] === undefined || u[name] === null) return;
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(target, tex);
      gl.uniform1i(u[name], unit++);
    };
    bindTex("uHash", gl.TEXTURE_2D, this.hashTex);
    if (this.gridTex) bindTex("uGrid", gl.TEXTURE_3D, this.gridTex);
    bindTex("uMask0", gl.TEXTURE_2D, targets.mask.m0);
    bindTex("uMask1", gl.TEXTURE_2D, targets.mask.m1);
    if (u.uMaskBlock) {
      const b = opts.block;
      gl.uniform1i(u.uMaskBlock, b);
      gl.uniform2i(u.uMaskSize, Math.ceil(cam.width / b), Math.ceil(cam.height / b));
      gl.uniform1i(u.uDilate, b > 1 ? opts.dilate : 0);
    }
  }

  bindPolicy(p, cam, opts) {
    const gl = this.gl;
    gl.useProgram(p.program);
    this.setCamera(p.uniforms, cam, opts.block, opts.jitter);
    gl.uniform4fv(p.uniforms.uPolicyBias0, this.policyBias0(cam.c2w));
    if (this.policyUbo) {
      this.policyBuffers.forEach((b, i) => gl.bindBufferBase(gl.UNIFORM_BUFFER, i, b));
      gl.uniform4fv(p.uniforms.uPolicyBias, this.policyBias);
    } else {
      gl.activeTexture(gl.TEXTURE0);
      gl.bindTexture(gl.TEXTURE_2D, this.policyTex);
      gl.uniform1i(p.uniforms.uPolicy, 0);
    }
    gl.activeTexture(gl.TEXTURE1);
    gl.bindTexture(gl.TEXTURE_3D, this.gridTex);
    gl.uniform1i(p.uniforms.uGrid, 1);
  }

  /**
   * One draw of a frame of `cam` ({c2w, width, height, fx, fy, cx, cy}) with sampler `mode`: d.pass "policy"
   * over the rectangle d (x, y, w, h) of policy blocks, or "march" over the rectangle d of pixels, into
   * `targets` (targets.js). opts: block (pixels per policy block side: 1, 2 or 4), dilate (0, 1, 2: see
   * shaders.js), jitter ([dx, dy] pixels; [0, 0] for the exact frame).
   */
  draw(d, cam, mode, targets, opts) {
    const gl = this.gl;
    const progs = this.program(mode);
    gl.bindVertexArray(this.vao);
    gl.disable(gl.BLEND);
    gl.enable(gl.SCISSOR_TEST);
    gl.scissor(d.x, d.y, d.w, d.h);
    if (d.pass === "policy") {
      gl.bindFramebuffer(gl.FRAMEBUFFER, targets.mask.fb);
      gl.viewport(0, 0, Math.ceil(cam.width / opts.block), Math.ceil(cam.height / opts.block));
      this.bindPolicy(progs.policy, cam, opts);
    } else {
      gl.bindFramebuffer(gl.FRAMEBUFFER, targets.work.fb);
      gl.viewport(0, 0, cam.width, cam.height);
      this.bindField(progs.march, cam, targets, opts);
    }
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.disable(gl.SCISSOR_TEST);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /** Frees every GPU resource of this bundle (a live bundle replaces its renderer when training moves on). */
  dispose() {
    const gl = this.gl;
    for (const t of [this.hashTex, this.gridTex, this.policyTex]) if (t) gl.deleteTexture(t);
    for (const b of this.fieldBlocks) gl.deleteBuffer(b.buffer);
    for (const b of this.policyBuffers ?? []) gl.deleteBuffer(b);
    for (const p of Object.values(this.programs)) {
      gl.deleteProgram(p.march.program);
      if (p.policy) gl.deleteProgram(p.policy.program);
    }
    gl.deleteVertexArray(this.vao);
    this.programs = {};
  }
}
