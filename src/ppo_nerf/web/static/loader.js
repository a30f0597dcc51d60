// Loading a bundle: manifest.json, then weights.bin with progress, checked against the manifest.

import { ViewerError } from "./gl.js";

export const FORMAT = "ppo-nerf-web";
export const FORMAT_VERSION = 1;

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
  if (m.format !== FORMAT || m.format_version !== FORMAT_VERSION) {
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

/** Typed views of the bundle's tensors. */
export class Tensors {
  constructor(manifest, buffer) {
    this.meta = manifest.tensors;
    this.buffer = buffer;
  }

  has(name) { return name in this.meta; }

  info(name) {
    const t = this.meta[name];
    if (!t) throw new ViewerError(`manifest.json: tensor ${name} is missing`);
    return t;
  }

  /** The raw view: Uint16Array of half floats, or Uint8Array. */
  raw(name) {
    const t = this.info(name);
    const n = t.shape.reduce((a, b) => a * b, 1);
    if (t.dtype === "float16") return new Uint16Array(this.buffer, t.offset, n);
    if (t.dtype === "uint8") return new Uint8Array(this.buffer, t.offset, n);
    throw new ViewerError(`tensor ${name}: unsupported dtype ${t.dtype}`);
  }

  /** Float32Array (exact decode of float16). */
  float(name) {
    const h = this.raw(name);
    const out = new Float32Array(h.length);
    for (let i = 0; i < h.length; i++) out[i] = HALF_TABLE[h[i]];
    return out;
  }

  shape(name) { return this.info(name).shape; }
}
