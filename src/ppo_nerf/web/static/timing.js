// Knowing when the GPU is done without waiting for it: fences, timer queries and pixel buffers, all polled
// once per animation frame (WebGL updates their status only between tasks, so polling within one is useless).
//
//   Fence            signalled when every command before it has run: a batch of draws is finished
//   GpuTimer         EXT_disjoint_timer_query_webgl2 around a batch: its GPU time, a frame or two later;
//                    null where the extension is missing (wall-clock time from submit to fence is used then)
//   PixelReadback    readPixels into a pixel buffer + a fence; the bytes are copied out once the fence is signalled

export class Fence {
  constructor(gl) {
    this.gl = gl;
    this.sync = gl.fenceSync(gl.SYNC_GPU_COMMANDS_COMPLETE, 0);
    gl.flush(); // a fence that is never flushed is never signalled
  }

  done() {
    const gl = this.gl;
    if (!this.sync) return true;
    if (gl.getSyncParameter(this.sync, gl.SYNC_STATUS) !== gl.SIGNALED) return false;
    gl.deleteSync(this.sync);
    this.sync = null;
    return true;
  }

  dispose() {
    if (this.sync) this.gl.deleteSync(this.sync);
    this.sync = null;
  }
}

export class GpuTimer {
  /** A GpuTimer, or null where the GPU cannot time (or `mode` is "wall"). */
  static create(gl, mode = "auto") {
    if (mode === "wall") return null;
    const ext = gl.getExtension("EXT_disjoint_timer_query_webgl2");
    return ext ? new GpuTimer(gl, ext) : null;
  }

  constructor(gl, ext) {
    this.gl = gl;
    this.ext = ext;
    this.pending = [];  // [{ query, tag }] in submission order
    this.active = null; // the query between begin() and end()
  }

  begin(tag) {
    const gl = this.gl;
    const query = gl.createQuery();
    gl.beginQuery(this.ext.TIME_ELAPSED_EXT, query);
    this.active = { query, tag };
  }

  end() {
    if (!this.active) return;
    this.gl.endQuery(this.ext.TIME_ELAPSED_EXT);
    this.pending.push(this.active);
    this.active = null;
  }

  /** [{ tag, ms }] of the queries whose result arrived (ms null where a disjoint event spoiled it). */
  poll() {
    const gl = this.gl;
    const out = [];
    const disjoint = gl.getParameter(this.ext.GPU_DISJOINT_EXT);
    while (this.pending.length) {
      const { query, tag } = this.pending[0];
      if (!gl.getQueryParameter(query, gl.QUERY_RESULT_AVAILABLE)) break;
      const ns = gl.getQueryParameter(query, gl.QUERY_RESULT);
      gl.deleteQuery(query);
      this.pending.shift();
      out.push({ tag, ms: disjoint ? null : ns / 1e6 });
    }
    return out;
  }

  dispose() {
    for (const { query } of this.pending) this.gl.deleteQuery(query);
    if (this.active) this.gl.deleteQuery(this.active.query);
    this.pending = [];
    this.active = null;
  }
}

export class PixelReadback {
  constructor(gl) {
    this.gl = gl;
    this.buffer = gl.createBuffer();
    this.bytes = 0;     // the buffer's size
    this.job = null;    // { fence, width, height, tag } of the read in flight
  }

  get busy() { return this.job !== null; }

  /** Starts reading width x height RGBA bytes from the bound READ_FRAMEBUFFER; false while a read is in flight. */
  start(width, height, tag) {
    if (this.job) return false;
    const gl = this.gl;
    const n = width * height * 4;
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, this.buffer);
    if (n > this.bytes) {
      gl.bufferData(gl.PIXEL_PACK_BUFFER, n, gl.STREAM_READ);
      this.bytes = n;
    }
    gl.readPixels(0, 0, width, height, gl.RGBA, gl.UNSIGNED_BYTE, 0);
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, null);
    this.job = { fence: new Fence(gl), width, height, tag };
    return true;
  }

  /** { width, height, pixels, tag } once the read in flight has landed, else null. */
  poll() {
    if (!this.job || !this.job.fence.done()) return null;
    const gl = this.gl;
    const { width, height, tag } = this.job;
    const pixels = new Uint8Array(width * height * 4);
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, this.buffer);
    gl.getBufferSubData(gl.PIXEL_PACK_BUFFER, 0, pixels);
    gl.bindBuffer(gl.PIXEL_PACK_BUFFER, null);
    this.job = null;
    return { width, height, pixels, tag };
  }

  /** Forgets the read in flight (its frame was replaced, or the context is gone). */
  cancel() {
    if (this.job) this.job.fence.dispose();
    this.job = null;
  }

  dispose() {
    this.cancel();
    this.gl.deleteBuffer(this.buffer);
  }
}

/** Mean of the alpha bytes (samples per pixel) of an RGBA frame. */
export function meanAlpha(frame) {
  const px = frame.pixels;
  let sum = 0;
  for (let i = 3; i < px.length; i += 4) sum += px[i];
  return sum / (frame.width * frame.height);
}
