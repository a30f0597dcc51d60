// Small WebGL2 helpers: capability checks, programs, textures, uniform buffers.

export class ViewerError extends Error {}

/** options.alpha: a canvas the page shows through (the display pass writes premultiplied colour). */
export function createContext(canvas, options = {}) {
  const gl = canvas.getContext("webgl2", { antialias: false, depth: false, alpha: !!options.alpha, premultipliedAlpha: true,
    preserveDrawingBuffer: true, powerPreference: "high-performance" });
  if (!gl) {
    throw new ViewerError("This browser has no WebGL2: the viewer needs it (try a recent Chrome, Firefox, " +
      "Safari or Edge, with hardware acceleration on).");
  }
  return gl;
}

/** Checks the features the renderer relies on; throws a ViewerError that says which one is missing. */
export function checkCapabilities(gl, needs) {
  const lim = (p) => gl.getParameter(p);
  const problems = [];
  if (lim(gl.MAX_TEXTURE_SIZE) < needs.textureSize) {
    problems.push(`textures of ${needs.textureSize} px (this GPU: ${lim(gl.MAX_TEXTURE_SIZE)})`);
  }
  if (needs.texture3d && lim(gl.MAX_3D_TEXTURE_SIZE) < needs.texture3d) {
    problems.push(`3D textures of ${needs.texture3d}^3 (this GPU: ${lim(gl.MAX_3D_TEXTURE_SIZE)})`);
  }
  if (lim(gl.MAX_UNIFORM_BLOCK_SIZE) < needs.uniformBlockBytes) {
    problems.push(`uniform blocks of ${needs.uniformBlockBytes} bytes (this GPU: ${lim(gl.MAX_UNIFORM_BLOCK_SIZE)})`);
  }
  if (lim(gl.MAX_FRAGMENT_UNIFORM_BLOCKS) < needs.uniformBlocks) {
    problems.push(`${needs.uniformBlocks} uniform blocks (this GPU: ${lim(gl.MAX_FRAGMENT_UNIFORM_BLOCKS)})`);
  }
  // float textures: half-float table and float32 policy tiles must upload and be sampled
  for (const [fmt, name, type, comps] of [[gl.RG16F, "RG16F", gl.HALF_FLOAT, 2], [gl.RGBA32F, "RGBA32F", gl.FLOAT, 4]]) {
    const t = gl.createTexture();
    gl.bindTexture(gl.TEXTURE_2D, t);
    while (gl.getError() !== gl.NO_ERROR) { /* clear */ }
    const data = type === gl.FLOAT ? new Float32Array(comps) : new Uint16Array(comps);
    gl.texImage2D(gl.TEXTURE_2D, 0, fmt, 1, 1, 0, comps === 2 ? gl.RG : gl.RGBA, type, data);
    if (gl.getError() !== gl.NO_ERROR) problems.push(`${name} float textures`);
    gl.deleteTexture(t);
  }
  if (problems.length) {
    throw new ViewerError(`This GPU/browser lacks what the viewer needs: ${problems.join("; ")}.`);
  }
}

export function compile(gl, vsSource, fsSource, label) {
  const make = (type, src) => {
    const s = gl.createShader(type);
    gl.shaderSource(s, src);
    gl.compileShader(s);
    if (!gl.getShaderParameter(s, gl.COMPILE_STATUS)) {
      const log = gl.getShaderInfoLog(s);
      console.error(src.split("\n").map((l, i) => `${i + 1}: ${l}`).join("\n"));
      throw new ViewerError(`${label}: shader does not compile: ${log}`);
    }
    return s;
  };
  const p = gl.createProgram();
  gl.attachShader(p, make(gl.VERTEX_SHADER, vsSource));
  gl.attachShader(p, make(gl.FRAGMENT_SHADER, fsSource));
  gl.linkProgram(p);
  if (!gl.getProgramParameter(p, gl.LINK_STATUS)) {
    throw new ViewerError(`${label}: program does not link: ${gl.getProgramInfoLog(p)}`);
  }
  const uniforms = {};
  const n = gl.getProgramParameter(p, gl.ACTIVE_UNIFORMS);
  for (let i = 0; i < n; i++) {
    const info = gl.getActiveUniform(p, i);
    const name = info.name.replace(/\[0\]$/, "");
    uniforms[name] = gl.getUniformLocation(p, info.name);
  }
  return { program: p, uniforms };
}

export function texture2D(gl, internalFormat, format, type, width, height, data) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_2D, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage2D(gl.TEXTURE_2D, 0, internalFormat, width, height, 0, format, type, data);
  for (const [k, v] of [[gl.TEXTURE_MIN_FILTER, gl.NEAREST], [gl.TEXTURE_MAG_FILTER, gl.NEAREST],
    [gl.TEXTURE_WRAP_S, gl.CLAMP_TO_EDGE], [gl.TEXTURE_WRAP_T, gl.CLAMP_TO_EDGE]]) {
    gl.texParameteri(gl.TEXTURE_2D, k, v);
  }
  return t;
}

export function texture3D(gl, internalFormat, format, type, size, data) {
  const t = gl.createTexture();
  gl.bindTexture(gl.TEXTURE_3D, t);
  gl.pixelStorei(gl.UNPACK_ALIGNMENT, 1);
  gl.texImage3D(gl.TEXTURE_3D, 0, internalFormat, size, size, size, 0, format, type, data);
  for (const [k, v] of [[gl.TEXTURE_MIN_FILTER, gl.NEAREST], [gl.TEXTURE_MAG_FILTER, gl.NEAREST]]) {
    gl.texParameteri(gl.TEXTURE_3D, k, v);
  }
  return t;
}

export function uniformBuffer(gl, data) {
  const b = gl.createBuffer();
  gl.bindBuffer(gl.UNIFORM_BUFFER, b);
  gl.bufferData(gl.UNIFORM_BUFFER, data, gl.STATIC_DRAW);
  gl.bindBuffer(gl.UNIFORM_BUFFER, null);
  return b;
}

/** A framebuffer with the given colour textures as attachments 0..n-1. */
export function framebuffer(gl, textures) {
  const fb = gl.createFramebuffer();
  gl.bindFramebuffer(gl.FRAMEBUFFER, fb);
  textures.forEach((t, i) => gl.framebufferTexture2D(gl.FRAMEBUFFER, gl.COLOR_ATTACHMENT0 + i, gl.TEXTURE_2D, t, 0));
  gl.drawBuffers(textures.map((_, i) => gl.COLOR_ATTACHMENT0 + i));
  const status = gl.checkFramebufferStatus(gl.FRAMEBUFFER);
  gl.bindFramebuffer(gl.FRAMEBUFFER, null);
  if (status !== gl.FRAMEBUFFER_COMPLETE) {
    throw new ViewerError(`render target incomplete (status 0x${status.toString(16)})`);
  }
  return fb;
}
