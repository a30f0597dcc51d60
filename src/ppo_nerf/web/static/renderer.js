// The WebGL2 renderer: GPU resources for one bundle and the passes of one frame.
//
//   ppo:        policy pass (per pixel: state -> actor MLP -> 192-bit mask in two RGBA32UI targets)
//               -> marching pass over the selected intervals only, with early termination
//   occupancy:  marching pass that skips intervals in empty grid cells, with early termination
//   uniform:    marching pass over every interval
// The marching pass writes colour to RGB and the number of field evaluations to alpha of an RGBA8
// target; a display pass shows it (or its samples-per-pixel heat map) on the canvas.

import { fieldLayout } from "./field.js";
import { compile, checkCapabilities, framebuffer, texture2D, texture3D, uniformBuffer, ViewerError } from "./gl.js";
import { FULLSCREEN_VS } from "./glsl.js";
import { policyBlocks, policyFS, policyLayout } from "./policy.js";
import { DISPLAY_FS, marchFS } from "./shaders.js";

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

export class Renderer {
  /** options.policyWeights: "auto" (uniform blocks where they fit, else a texture), "uniform" or "texture". */
  constructor(gl, manifest, tensors, options = {}) {
    this.gl = gl;
    this.manifest = manifest;
    this.modes = manifest.sampler.modes;
    this.programs = {};
    this.targets = null;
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
    this.display = compile(gl, FULLSCREEN_VS, DISPLAY_FS, "display");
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

  ensureTargets(width, height) {
    if (this.targets && this.targets.width === width && this.targets.height === height) return;
    const gl = this.gl;
    if (this.targets) {
      for (const t of this.targets.textures) gl.deleteTexture(t);
      for (const f of this.targets.fbs) gl.deleteFramebuffer(f);
    }
    const color = texture2D(gl, gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE, width, height, null);
    const m0 = texture2D(gl, gl.RGBA32UI, gl.RGBA_INTEGER, gl.UNSIGNED_INT, width, height, null);
    const m1 = texture2D(gl, gl.RGBA32UI, gl.RGBA_INTEGER, gl.UNSIGNED_INT, width, height, null);
    const frameFb = framebuffer(gl, [color]);
    const maskFb = framebuffer(gl, [m0, m1]);
    this.targets = { width, height, color, m0, m1, frameFb, maskFb, textures: [color, m0, m1], fbs: [frameFb, maskFb] };
  }

  setCamera(u, cam) {
    const gl = this.gl;
    const m = cam.c2w; // row-major 4x4
    gl.uniform3f(u.uOrigin, m[3], m[7], m[11]);
    gl.uniformMatrix3fv(u.uRot, false, [m[0], m[4], m[8], m[1], m[5], m[9], m[2], m[6], m[10]]);
    gl.uniform4f(u.uIntr, cam.fx, cam.fy, cam.cx, cam.cy);
    gl.uniform2f(u.uSize, cam.width, cam.height);
    const [lo, hi] = this.manifest.scene.aabb;
    gl.uniform3f(u.uAabbMin, lo[0], lo[1], lo[2]);
    gl.uniform3f(u.uAabbMax, hi[0], hi[1], hi[2]);
  }

  /** First policy layer's bias plus its origin columns times Fourier(origin), as the PyTorch float32 path. */
  policyBias0(c2w) {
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
    return out;
  }

  bindField(march, cam) {
    const gl = this.gl;
    const u = march.uniforms;
    gl.useProgram(march.program);
    this.setCamera(u, cam);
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
    bindTex("uMask0", gl.TEXTURE_2D, this.targets.m0);
    bindTex("uMask1", gl.TEXTURE_2D, this.targets.m1);
  }

  /** Renders one frame of `cam` ({c2w, width, height, fx, fy, cx, cy}) with sampler `mode` into the frame target. */
  render(cam, mode) {
    const gl = this.gl;
    const progs = this.program(mode);
    this.ensureTargets(cam.width, cam.height);
    const T = this.targets;
    gl.bindVertexArray(this.vao);
    gl.viewport(0, 0, cam.width, cam.height);
    gl.disable(gl.BLEND);
    if (progs.policy) {
      const p = progs.policy;
      gl.bindFramebuffer(gl.FRAMEBUFFER, T.maskFb);
      gl.useProgram(p.program);
      this.setCamera(p.uniforms, cam);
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
      gl.drawArrays(gl.TRIANGLES, 0, 3);
    }
    gl.bindFramebuffer(gl.FRAMEBUFFER, T.frameFb);
    this.bindField(progs.march, cam);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /** Frees every GPU resource of this bundle (a live bundle replaces its renderer when training moves on). */
  dispose() {
    const gl = this.gl;
    for (const t of [this.hashTex, this.gridTex, this.policyTex, ...(this.targets?.textures ?? [])]) if (t) gl.deleteTexture(t);
    for (const f of this.targets?.fbs ?? []) gl.deleteFramebuffer(f);
    for (const b of this.fieldBlocks) gl.deleteBuffer(b.buffer);
    for (const b of this.policyBuffers ?? []) gl.deleteBuffer(b);
    for (const p of Object.values(this.programs)) {
      gl.deleteProgram(p.march.program);
      if (p.policy) gl.deleteProgram(p.policy.program);
    }
    gl.deleteProgram(this.display.program);
    gl.deleteVertexArray(this.vao);
    this.targets = null;
  }

  /** Blocks until the GPU is done (a one-pixel read-back), so the caller can time the frame. */
  sync() {
    const gl = this.gl;
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.targets.frameFb);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  }

  /** The last frame as RGBA bytes, bottom row first (alpha = samples per pixel). */
  readFrame() {
    const gl = this.gl;
    const { width, height } = this.targets;
    const px = new Uint8Array(width * height * 4);
    gl.bindFramebuffer(gl.FRAMEBUFFER, this.targets.frameFb);
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, px);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    return { width, height, pixels: px };
  }

  /** Draws the last frame (or its heat map) over the whole canvas. */
  present(canvasWidth, canvasHeight, heat) {
    const gl = this.gl;
    const d = this.display;
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.viewport(0, 0, canvasWidth, canvasHeight);
    gl.useProgram(d.program);
    gl.activeTexture(gl.TEXTURE0);
    gl.bindTexture(gl.TEXTURE_2D, this.targets.color);
    gl.uniform1i(d.uniforms.uFrame, 0);
    gl.uniform2f(d.uniforms.uCanvas, canvasWidth, canvasHeight);
    gl.uniform1i(d.uniforms.uHeat, heat ? 1 : 0);
    gl.uniform1f(d.uniforms.uMaxSpp, this.manifest.sampler.n_bins);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }
}
