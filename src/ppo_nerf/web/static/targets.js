// The render targets of one canvas and the passes that turn finished frames into what it shows:
//
//   work   the frame being drawn, tile by tile: RGBA8 (rgb on the background, samples per pixel) + R8 opacity
//   mask   the PPO policy's 192-bit masks, two RGBA32UI (per pixel, or per 2x2 / 4x4 block)
//   mean   the running mean of a still camera's frames (rgb, opacity), two of them read and written in turn
//   shown  RGBA8 copy of the mean rgb and the last frame's samples per pixel: what snapshots and statistics read
//
// They belong to the canvas, not to a bundle, so a live update's new weights keep the frame on screen, and
// they are allocated at the full-resolution size once: a reduced-resolution frame uses their lower-left part.

import { compile, framebuffer, texture2D } from "./gl.js";
import { FULLSCREEN_VS } from "./glsl.js";
import { ACCUMULATE_FS, DISPLAY_FS } from "./shaders.js";

export class FrameTargets {
  constructor(gl) {
    this.gl = gl;
    this.width = 0;              // allocated size (the full-resolution frame)
    this.height = 0;
    this.textures = [];
    this.fbs = [];
    this.work = null;            // { fb, color, opacity }
    this.mask = null;            // { fb, m0, m1 }
    this.means = [];             // two { fb, mean }; both framebuffers also write `shown`
    this.shown = null;
    this.current = 0;            // the index in means of the mean on screen
    this.frame = { width: 0, height: 0 }; // the on-screen frame's size within the targets
    this.count = 0;              // frames averaged in the mean on screen (0: nothing on screen yet)
    // a float mean where the GPU renders to float (nearly every WebGL2 GPU); rounding every step to 8 bits
    // would leave banding in a long accumulation
    this.floatMean = !!gl.getExtension("EXT_color_buffer_float");
    this.accumulatePass = compile(gl, FULLSCREEN_VS, ACCUMULATE_FS, "accumulation pass");
    this.displayPass = compile(gl, FULLSCREEN_VS, DISPLAY_FS, "display pass");
    this.vao = gl.createVertexArray();
  }

  /** (Re)allocates every target at width x height; what was on screen is gone. */
  ensure(width, height) {
    if (width === this.width && height === this.height) return;
    const gl = this.gl;
    this.freeTargets();
    const tex = (internal, format, type) => {
      const t = texture2D(gl, internal, format, type, width, height, null);
      this.textures.push(t);
      return t;
    };
    const fb = (textures) => {
      const f = framebuffer(gl, textures);
      this.fbs.push(f);
      return f;
    };
    const color = tex(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE);
    const opacity = tex(gl.R8, gl.RED, gl.UNSIGNED_BYTE);
    this.work = { fb: fb([color, opacity]), color, opacity };
    const m0 = tex(gl.RGBA32UI, gl.RGBA_INTEGER, gl.UNSIGNED_INT);
    const m1 = tex(gl.RGBA32UI, gl.RGBA_INTEGER, gl.UNSIGNED_INT);
    this.mask = { fb: fb([m0, m1]), m0, m1 };
    this.shown = tex(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE);
    this.means = [0, 1].map(() => {
      const mean = this.floatMean ? tex(gl.RGBA16F, gl.RGBA, gl.HALF_FLOAT) : tex(gl.RGBA8, gl.RGBA, gl.UNSIGNED_BYTE);
      const f = fb([mean, this.shown]);
      gl.bindFramebuffer(gl.FRAMEBUFFER, f);
      gl.readBuffer(gl.COLOR_ATTACHMENT1); // read-backs of a mean's framebuffer read `shown`
      gl.bindFramebuffer(gl.FRAMEBUFFER, null);
      return { fb: f, mean };
    });
    this.width = width;
    this.height = height;
    this.count = 0;
    this.frame = { width: 0, height: 0 };
  }

  /** Folds the finished work frame (width x height) into the mean: as the first frame of a new mean, or as one more. */
  accumulate(width, height, first) {
    const gl = this.gl;
    const p = this.accumulatePass;
    const src = this.means[this.current];
    const dst = this.means[1 - this.current];
    this.count = first ? 1 : this.count + 1;
    gl.bindFramebuffer(gl.FRAMEBUFFER, dst.fb);
    gl.viewport(0, 0, width, height);
    gl.disable(gl.SCISSOR_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(p.program);
    [["uColor", this.work.color], ["uOpacity", this.work.opacity], ["uPrev", src.mean]].forEach(([name, t], unit) => {
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.uniform1i(p.uniforms[name], unit);
    });
    gl.uniform1f(p.uniforms.uWeight, 1 / this.count);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    this.current = 1 - this.current;
    this.frame = { width, height };
  }

  /** Draws the mean on screen (or its heat map) over the whole canvas. */
  present(canvasWidth, canvasHeight, { heat, transparent, background, maxSpp }) {
    if (!this.count) return;
    const gl = this.gl;
    const d = this.displayPass;
    const u = d.uniforms;
    gl.bindFramebuffer(gl.FRAMEBUFFER, null);
    gl.viewport(0, 0, canvasWidth, canvasHeight);
    gl.disable(gl.SCISSOR_TEST);
    gl.disable(gl.BLEND);
    gl.useProgram(d.program);
    [["uMean", this.means[this.current].mean], ["uShown", this.shown]].forEach(([name, t], unit) => {
      gl.activeTexture(gl.TEXTURE0 + unit);
      gl.bindTexture(gl.TEXTURE_2D, t);
      gl.uniform1i(u[name], unit);
    });
    gl.uniform2i(u.uFrame, this.frame.width, this.frame.height);
    gl.uniform2f(u.uCanvas, canvasWidth, canvasHeight);
    gl.uniform1i(u.uHeat, heat ? 1 : 0);
    gl.uniform1i(u.uTransparent, transparent ? 1 : 0);
    gl.uniform3f(u.uBackground, background[0], background[1], background[2]);
    gl.uniform1f(u.uMaxSpp, maxSpp);
    gl.bindVertexArray(this.vao);
    gl.drawArrays(gl.TRIANGLES, 0, 3);
  }

  /** Binds the framebuffer whose read-back gives `shown` (for an asynchronous read into a pixel buffer). */
  bindShownForRead() {
    this.gl.bindFramebuffer(this.gl.READ_FRAMEBUFFER, this.means[this.current].fb);
  }

  /** The frame on screen as RGBA bytes, bottom row first (alpha = samples per pixel). Synchronous: on request only. */
  readShown() {
    const gl = this.gl;
    const { width, height } = this.frame;
    const px = new Uint8Array(width * height * 4);
    this.bindShownForRead();
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, px);
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
    return { width, height, pixels: px };
  }

  freeTargets() {
    const gl = this.gl;
    for (const t of this.textures) gl.deleteTexture(t);
    for (const f of this.fbs) gl.deleteFramebuffer(f);
    this.textures = [];
    this.fbs = [];
    this.width = 0;
    this.height = 0;
  }

  dispose() {
    const gl = this.gl;
    this.freeTargets();
    gl.deleteProgram(this.accumulatePass.program);
    gl.deleteProgram(this.displayPass.program);
    gl.deleteVertexArray(this.vao);
  }
}

/** A PNG data URL of an RGBA frame from a read-back (bottom row first), opaque. */
export function framePng(f) {
  const c = document.createElement("canvas");
  c.width = f.width;
  c.height = f.height;
  const ctx = c.getContext("2d");
  const img = ctx.createImageData(f.width, f.height);
  const row = f.width * 4;
  for (let y = 0; y < f.height; y++) { // GL rows go bottom-up
    img.data.set(f.pixels.subarray((f.height - 1 - y) * row, (f.height - y) * row), y * row);
  }
  for (let i = 3; i < img.data.length; i += 4) img.data[i] = 255;
  ctx.putImageData(img, 0, 0);
  return c.toDataURL("image/png");
}
