// Loading a bundle: manifest.json, then weights.bin with progress, checked against the manifest; int8
// tensors decoded to float16 by the rule of src/ppo_nerf/web/quantize.py, bit for bit.

import { ViewerError } from "./gl.js";

export const FORMAT = "ppo-nerf-web";
export const FORMAT_VERSION = 3;
export const QUANT_SCHEME = "int8-block";

export async function fetchManifest(base = "") {
  let res;
  try {
    res = await fetch(`${base}manifest.json`, { cache: "no-store" });
  } catch (e) {
    throw new ViewerError(`manifest.json: cannot be fetched (${e.message})`);
  }
  if (!res.ok) throw new ViewerError(`manifest.json: HTTP ${res.status} (is this folder a bundle made by ppo-nerf export?)`);
  let m;
  try {
    m = await res.json();
  } catch (e) {
    throw new ViewerError(`manifest.json: not valid JSON (${e.message})`);
  }
  if (m.format === FORMAT && m.format_version !== FORMAT_VERSION) {
    throw new ViewerError(`manifest.json: a ${FORMAT} bundle of format version ${m.format_version}, this viewer reads v${FORMAT_VERSION}: re-export it with ppo-nerf export`);
  }
  if (m.format !== FORMAT) {
    throw new ViewerError(`manifest.json: format ${m.format} v${m.format_version}, this viewer reads ${FORMAT} v${FORMAT_VERSION}`);
  }
  return m;
}

/** weights.bin as an ArrayBuffer; onProgress(fraction) while it downloads. */
export async function fetchWeights(manifest, base = "", onProgress = () => {}) {
  const w = manifest.weights;
  const url = `${base}${w.file}?sha=${w.sha256.slice(0, 16)}`; // a re-export gets a fresh URL
  const res = await fetch(url, { cache: "no-cache" });
  if (!res.ok) throw new ViewerError(`${w.file}: HTTP ${res.status}`);
  const buf = new Uint8Array(w.bytes);
  let got = 0;
  if (res.body && res.body.getReader) {
    const reader = res.body.getReader();
    for (;;) {
      const { done, value } = await reader.read();
      if (done) break;
      if (got + value.length > w.bytes) throw new ViewerError(`${w.file}: larger than the manifest's ${w.bytes} bytes`);
      buf.set(value, got);
      got += value.length;
      onProgress(got / w.bytes);
    }
  } else {
    const all = new Uint8Array(await res.arrayBuffer());
    if (all.length > w.bytes) throw new ViewerError(`${w.file}: larger than the manifest's ${w.bytes} bytes`);
    buf.set(all);
    got = all.length;
  }
  if (got !== w.bytes) throw new ViewerError(`${w.file}: ${got} bytes, the manifest says ${w.bytes} (truncated download?)`);
  if (globalThis.crypto && crypto.subtle) { // only in secure contexts (https or localhost)
    const digest = new Uint8Array(await crypto.subtle.digest("SHA-256", buf));
    const hex = Array.from(digest, (b) => b.toString(16).padStart(2, "0")).join("");
    if (hex !== w.sha256) throw new ViewerError(`${w.file}: SHA-256 does not match manifest.json (stale or corrupt file)`);
  }
  return buf.buffer;
}

const HALF_TABLE = (() => {
  const t = new Float32Array(65536);
  for (let h = 0; h < 65536; h++) {
    const s = h & 0x8000 ? -1 : 1;
    const e = (h >> 10) & 0x1f;
    const m = h & 0x3ff;
    t[h] = e === 0 ? s * m * 2 ** -24 : e === 31 ? (m ? NaN : s * Infinity) : s * (1 + m / 1024) * 2 ** (e - 15);
  }
  return t;
})();

const F32 = new Float32Array(1);
const U32 = new Uint32Array(F32.buffer);

/** Round to nearest, ties to even, of y >= 0 (exact: every y here is a float32 times a power of two). */
function roundHalfEven(y) {
  const f = Math.floor(y);
  const d = y - f;
  return d > 0.5 || (d === 0.5 && f % 2 === 1) ? f + 1 : f;
}

/** The float16 bits of a float32 value, rounded to nearest even (as numpy's astype(float16)). */
export function halfBits(v) {
  F32[0] = v;
  const x = U32[0];
  const sign = (x >>> 16) & 0x8000;
  const a = Math.abs(F32[0]);
  if (Number.isNaN(a)) return sign | 0x7e00;
  if (a < 2 ** -14) return sign | roundHalfEven(a * 2 ** 24); // subnormal; 1024 is the smallest normal's bits
  let e = ((x >>> 23) & 0xff) - 127;
  let m = roundHalfEven((a / 2 ** e - 1) * 1024);
  if (m === 1024) { e += 1; m = 0; }
  return e > 15 ? sign | 0x7c00 : sign | ((e + 15) << 10) | m;
}

/** float16(float32(q) * scale[row / blockRows]) as half-float bits: per block, a table of its 256 values. */
export function dequantize(q, scales, rowLength, blockRows) {
  const out = new Uint16Array(q.length);
  const lut = new Uint16Array(256);
  const perBlock = rowLength * blockRows;
  if (scales.length * perBlock < q.length) throw new ViewerError(`${scales.length} scales do not cover ${q.length} values`);
  for (let b = 0, i = 0; i < q.length; b++) {
    const s = scales[b];
    for (let k = -128; k < 128; k++) lut[k + 128] = halfBits(Math.fround(k * s));
    const end = Math.min(i + perBlock, q.length);
    for (; i < end; i++) out[i] = lut[q[i] + 128];
  }
  return out;
}

/** Typed views of the bundle's tensors. */
export class Tensors {
  constructor(manifest, buffer) {
    this.meta = manifest.tensors;
    this.buffer = buffer;
    this.decoded = new Map();
  }

  has(name) { return name in this.meta; }

  info(name) {
    const t = this.meta[name];
    if (!t) throw new ViewerError(`manifest.json: tensor ${name} is missing`);
    return t;
  }

  /** The stored view: Uint16Array of half floats (an int8 tensor decoded to them), Uint8Array or Float32Array. */
  raw(name) {
    const t = this.info(name);
    const n = t.shape.reduce((a, b) => a * b, 1);
    if (t.dtype === "float16") return new Uint16Array(this.buffer, t.offset, n);
    if (t.dtype === "uint8") return new Uint8Array(this.buffer, t.offset, n);
    if (t.dtype === "float32") return new Float32Array(this.buffer, t.offset, n);
    if (t.dtype === "int8" && t.quantization) return this.dequantized(name, t, n);
    throw new ViewerError(`tensor ${name}: unsupported dtype ${t.dtype}`);
  }

  dequantized(name, t, n) {
    if (!this.decoded.has(name)) {
      const qz = t.quantization;
      if (qz.scheme !== QUANT_SCHEME) throw new ViewerError(`tensor ${name}: quantization ${qz.scheme} is not ${QUANT_SCHEME}`);
      const scales = this.raw(qz.scale);
      const rowLength = t.shape.slice(1).reduce((a, b) => a * b, 1);
      this.decoded.set(name, dequantize(new Int8Array(this.buffer, t.offset, n), scales, rowLength, qz.block_rows));
    }
    return this.decoded.get(name);
  }

  /** Float32Array (exact decode of float16). */
  float(name) {
    if (this.info(name).dtype === "float32") return Float32Array.from(this.raw(name));
    const h = this.raw(name);
    const out = new Float32Array(h.length);
    for (let i = 0; i < h.length; i++) out[i] = HALF_TABLE[h[i]];
    return out;
  }

  shape(name) { return this.info(name).shape; }
}
