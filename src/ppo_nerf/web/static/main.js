// The viewer page: loads the bundle next to it, renders on demand, and exposes window.ppoNerf for tests:
//   ready             true after the first full frame at the requested camera
//   frameMs           GPU time of the last frame (render + one-pixel read-back), ms
//   samplesPerPixel   mean field evaluations per pixel of the last measured frame
//   sampler           "ppo" | "occupancy" | "uniform"
//   snapshot()        PNG data URL of the last frame at its native size (also the "save image" button)
//   benchmark(n, sampler?)  renders n frames, resolves to {medianMs, meanMs, framesMs, samplesPerPixel}
//   error             the message shown when something failed, else null
//   gpu               the WebGL renderer string (SwiftShader on a machine without a GPU)
//   policyWeights     "uniform" (uniform blocks) or "texture": where the policy's weights live

import { OrbitControls, parseHash, pinhole } from "./camera.js";
import { createContext, ViewerError } from "./gl.js";
import { fetchManifest, fetchWeights, Tensors } from "./loader.js";
import { Renderer } from "./renderer.js";

const $ = (id) => document.getElementById(id);
const canvas = $("view");
// Every field the page keeps, declared here and nowhere else.
const state = {
  manifest: null,       // the manifest of the weights on screen, its `live` flag as the last poll saw it
  renderer: null,       // the Renderer of the weights on screen (a live update swaps in a new one)
  controls: null,       // OrbitControls: the camera of the next frame
  opts: {},             // the URL's options (parseHash), plus `fixed` when the URL pins the camera or size
  sampler: null,        // the mode the next frame renders with
  heat: false,          // show the samples-per-pixel heat map instead of the image
  scale: 0.5,           // render size / canvas size in the free view
  gl: null,             // the canvas's WebGL2 context, kept for the renderers of later live updates
  dirty: true,          // something changed since the last frame: the loop renders again
  lastSppUpdate: 0,     // performance.now() of the last samples-per-pixel read-back (a full read-back is slow)
  sppPending: false,    // frames were drawn without a read-back: refresh the figure once the camera rests
  benchmarking: false,  // benchmark() owns the GPU: the loop draws nothing meanwhile
  liveFailures: 0,      // manifest polls that failed in a row (three: the server, i.e. training, is gone)
  failedSha: undefined, // SHA-256 of a live export this GPU cannot show, not downloaded again (undefined, not
                        // null: a manifest without a checksum matches it and is never loaded)
  ended: false,         // training ended: the stats say so
};

const api = {
  ready: false, frameMs: null, samplesPerPixel: null, sampler: null, error: null, step: null, width: null, height: null,
  gpu: null, policyWeights: null,
  snapshot, benchmark, setSampler: (s) => setSampler(s),
};
window.ppoNerf = api;

function fail(message) {
  api.error = message;
  $("loading").hidden = true;
  const box = $("error");
  box.textContent = message;
  box.hidden = false;
  console.error(message);
}

function setProgress(text, fraction) {
  $("loading-text").textContent = text;
  if (fraction !== undefined) $("progress").value = fraction;
}

/** The camera of the next frame: the URL's exact camera, or the orbit camera at the canvas size. */
function currentCamera() {
  const o = state.opts;
  const m = state.manifest;
  const fov = o.fovX ?? m.camera.fov_x;
  if (o.fixed) return pinhole(state.controls.c2w(), o.width, o.height, fov);
  const w = Math.max(1, Math.round(canvas.width * state.scale));
  const h = Math.max(1, Math.round(canvas.height * state.scale));
  return pinhole(state.controls.c2w(), w, h, fov);
}

function resizeCanvas() {
  const o = state.opts;
  if (o.fixed) {
    canvas.width = o.width;
    canvas.height = o.height;
    canvas.style.width = `${o.width}px`;
    canvas.style.height = `${o.height}px`;
  } else {
    const dpr = window.devicePixelRatio || 1;
    canvas.width = Math.max(1, Math.round(canvas.clientWidth * dpr));
    canvas.height = Math.max(1, Math.round(canvas.clientHeight * dpr));
  }
  state.dirty = true;
}

function meanSpp(frame) {
  const px = frame.pixels;
  let sum = 0;
  for (let i = 3; i < px.length; i += 4) sum += px[i];
  return sum / (frame.width * frame.height);
}

function renderFrame(measureSpp) {
  const r = state.renderer;
  const cam = currentCamera();
  const t0 = performance.now();
  r.render(cam, state.sampler);
  r.sync();
  const ms = performance.now() - t0;
  api.frameMs = ms;
  api.width = cam.width;
  api.height = cam.height;
  r.present(canvas.width, canvas.height, state.heat);
  if (measureSpp) {
    api.samplesPerPixel = meanSpp(r.readFrame());
    state.lastSppUpdate = performance.now();
  }
  return ms;
}

function updateStats() {
  if (api.frameMs === null) return;
  const fps = api.frameMs ? 1000 / api.frameMs : 0;
  const spp = api.samplesPerPixel === null ? "–" : api.samplesPerPixel.toFixed(2);
  const phase = state.manifest.live ? " (training)" : state.ended ? " (training ended)" : "";
  const step = api.step === null ? "" : ` · step ${api.step}${phase}`;
  $("stats").textContent = `${api.frameMs.toFixed(1)} ms · ${fps.toFixed(1)} fps · ${spp} samples/px\n` +
    `${state.sampler} · ${api.width}×${api.height}${step}`;
  $("legend").hidden = !state.heat;
}

function loop() {
  if (state.renderer && state.dirty && !state.benchmarking) {
    state.dirty = false;
    try {
      const measure = !api.ready || performance.now() - state.lastSppUpdate > 250;
      renderFrame(measure);
      if (!api.ready) {
        api.ready = true;
        $("loading").hidden = true;
      }
      updateStats();
      if (!measure) state.sppPending = true;
    } catch (e) {
      fail(e instanceof ViewerError ? e.message : `render failed: ${e.message}`);
      return;
    }
  } else if (state.sppPending && state.renderer && !state.benchmarking) {
    // the camera stopped moving: one read-back brings the samples-per-pixel figure up to date
    state.sppPending = false;
    api.samplesPerPixel = meanSpp(state.renderer.readFrame());
    updateStats();
  }
  requestAnimationFrame(loop);
}

function setSampler(s) {
  if (!state.manifest.sampler.modes.includes(s)) {
    throw new ViewerError(`sampler ${s} is not in this bundle (${state.manifest.sampler.modes.join(", ")})`);
  }
  state.sampler = s;
  api.sampler = s;
  $("sampler").value = s;
  state.dirty = true;
}

function snapshot() {
  const f = state.renderer.readFrame();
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

async function benchmark(n = 10, sampler = null) {
  if (sampler) setSampler(sampler);
  state.benchmarking = true;
  try {
    renderFrame(false); // warm-up: compiles the programs of this sampler
    const framesMs = [];
    for (let i = 0; i < n; i++) {
      framesMs.push(renderFrame(false));
      await new Promise((r) => setTimeout(r, 0));
    }
    api.samplesPerPixel = meanSpp(state.renderer.readFrame());
    const sorted = [...framesMs].sort((a, b) => a - b);
    const mid = sorted.length >> 1;
    const medianMs = sorted.length % 2 ? sorted[mid] : 0.5 * (sorted[mid - 1] + sorted[mid]);
    updateStats();
    return { sampler: state.sampler, medianMs, meanMs: framesMs.reduce((a, b) => a + b, 0) / n, framesMs,
      samplesPerPixel: api.samplesPerPixel, width: api.width, height: api.height };
  } finally {
    state.benchmarking = false;
  }
}

async function loadWeights(manifest) {
  const buffer = await fetchWeights(manifest, "", (p) => setProgress(`downloading weights.bin (${(manifest.weights.bytes / 2 ** 20).toFixed(1)} MiB)`, p));
  setProgress("building textures and shaders…", 1);
  return new Tensors(manifest, buffer);
}

/** In a live bundle (`ppo-nerf train --view`) the manifest changes as training goes on. */
async function pollLive() {
  let m = null;
  try {
    m = await fetchManifest();
    state.liveFailures = 0;
  } catch (e) {
    // three misses in a row: the server is gone, i.e. training ended
    state.liveFailures += 1;
    if (state.liveFailures >= 3) {
      state.manifest = { ...state.manifest, live: false };
      state.ended = true;
      updateStats();
    }
  }
  const sha = m?.weights?.sha256;
  if (m && sha !== state.renderer.manifest.weights.sha256 && sha !== state.failedSha) {
    const old = state.renderer;
    try {
      state.renderer = new Renderer(state.gl, m, await loadWeights(m), { policyWeights: state.opts.policy });
      renderFrame(true); // the swap is complete once the new renderer has a frame
      old.dispose();
      api.policyWeights = state.renderer.policyWeights;
    } catch (e) {
      // a half-written export is retried at the next poll; a bundle this GPU cannot show is not
      if (state.renderer !== old) state.renderer.dispose();
      state.renderer = old;
      if (e instanceof ViewerError && !/SHA-256|bytes/.test(e.message)) state.failedSha = sha;
      console.warn(`live update skipped: ${e.message}`);
    }
  }
  if (m) {
    state.manifest = { ...state.renderer.manifest, live: m.live };
    if (!m.live) state.ended = true;
    api.step = state.renderer.manifest.source?.step ?? api.step;
    state.dirty = true;
  }
  if (state.manifest.live) setTimeout(pollLive, 2000);
}

function setupPanel() {
  const m = state.manifest;
  const sel = $("sampler");
  for (const mode of m.sampler.modes) sel.add(new Option(mode, mode));
  sel.value = state.sampler;
  sel.addEventListener("change", () => setSampler(sel.value));
  const scale = $("scale");
  scale.value = state.scale;
  $("scale-value").textContent = Number(state.scale).toFixed(2);
  scale.disabled = !!state.opts.fixed;
  scale.addEventListener("input", () => {
    state.scale = Number(scale.value);
    $("scale-value").textContent = state.scale.toFixed(2);
    state.dirty = true;
  });
  const heat = $("heat");
  heat.checked = state.heat;
  heat.addEventListener("change", () => { state.heat = heat.checked; state.dirty = true; });
  $("save").addEventListener("click", () => {
    const a = document.createElement("a");
    a.href = snapshot();
    a.download = `ppo-nerf-${state.sampler}.png`;
    a.click();
  });
  // ticks at 0, 1, 4, 16, 64 and n_bins on the heat map's log scale
  const ticks = $("legend").querySelectorAll(".ticks span");
  [0, 1, 4, 16, 64, m.sampler.n_bins].forEach((v, i) => {
    ticks[i].textContent = String(v);
    ticks[i].style.left = `${(100 * Math.log(1 + v) / Math.log(1 + m.sampler.n_bins)).toFixed(1)}%`;
    ticks[i].hidden = v > m.sampler.n_bins;
  });
  $("panel").hidden = false;
  $("overlay").hidden = state.opts.overlay === false;
}

async function main() {
  let opts;
  try {
    opts = parseHash(location.hash);
  } catch (e) {
    fail(e.message);
    return;
  }
  try {
    const manifest = await fetchManifest();
    state.manifest = manifest;
    api.step = manifest.source?.step ?? null;
    const cam = manifest.camera;
    opts.fixed = opts.c2w !== undefined || opts.width !== undefined || opts.height !== undefined;
    if (opts.fixed) {
      opts.width = opts.width ?? cam.width;
      opts.height = opts.height ?? cam.height;
      document.body.classList.add("fixed");
    }
    state.opts = opts;
    state.heat = !!opts.heatmap;
    if (opts.scale) state.scale = opts.scale;
    const sampler = opts.sampler ?? manifest.sampler.kind;
    if (!manifest.sampler.modes.includes(sampler)) {
      throw new ViewerError(`URL: sampler=${sampler} is not in this bundle (it has ${manifest.sampler.modes.join(", ")})`);
    }
    state.gl = createContext(canvas);
    const dbg = state.gl.getExtension("WEBGL_debug_renderer_info");
    api.gpu = state.gl.getParameter(dbg ? dbg.UNMASKED_RENDERER_WEBGL : state.gl.RENDERER);
    const tensors = await loadWeights(manifest);
    state.renderer = new Renderer(state.gl, manifest, tensors, { policyWeights: opts.policy });
    api.policyWeights = state.renderer.policyWeights;
    state.sampler = sampler;
    api.sampler = sampler;
    state.controls = new OrbitControls(opts.c2w ?? cam.c2w, cam.target, cam.up);
    state.controls.attach(canvas, () => { state.dirty = true; });
    setupPanel();
    resizeCanvas();
    window.addEventListener("resize", resizeCanvas);
    window.addEventListener("hashchange", () => location.reload());
    canvas.addEventListener("webglcontextlost", (e) => { e.preventDefault(); fail("The GPU reset the WebGL context (a frame took too long?). Reload the page, perhaps with a lower resolution."); });
    requestAnimationFrame(loop);
    if (manifest.live) setTimeout(pollLive, 2000);
  } catch (e) {
    fail(e instanceof ViewerError ? e.message : `viewer failed: ${e.message}`);
  }
}

main();
