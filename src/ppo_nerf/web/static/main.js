// The viewer page (index.html): one viewer (viewer.js) over the whole window, a loading bar, the stats overlay,
// the panel, live polling, and window.ppoNerf for tests:
//   ready             true after the first full-resolution frame at the requested camera
//   frameMs           time of the last finished frame (GPU timer queries where present, else wall clock), ms
//   samplesPerPixel   mean field evaluations per pixel of the last measured frame
//   sampler           "ppo" | "occupancy" | "uniform"
//   snapshot()        PNG data URL of the frame on screen at its native size (also the "save image" button)
//   error             the message shown when something failed, else null
//   gpu               the WebGL renderer string (SwiftShader on a machine without a GPU)
//   policyWeights     "uniform" (uniform blocks) or "texture": where the policy's weights live
//   interactiveMs     median time of the frames drawn while the camera moved
//   renderScale       the frame on screen's size / the full-resolution size (1 once refined)
//   accumulated       full-resolution frames averaged in the frame on screen (0 while it is a reduced one)
//   frameBudgetMs     the frame-time budget
//   overBudget, frames, timer ("gpu" | "wall"), firstFrameMs, readyMs (since navigation), viewer (viewer.js)

import { parseHash } from "./camera.js";
import { pollLive } from "./live.js";
import { createViewer } from "./viewer.js";

const $ = (id) => document.getElementById(id);
const canvas = $("view");

const api = {
  ready: false, frameMs: null, samplesPerPixel: null, sampler: null, error: null, step: null, width: null, height: null,
  gpu: null, policyWeights: null, interactiveMs: null, renderScale: null, accumulated: 0, frameBudgetMs: null,
  overBudget: false, frames: 0, timer: null, firstFrameMs: null, readyMs: null, viewer: null,
  snapshot: () => api.viewer.snapshot(),
  setSampler: (s) => api.viewer.setSampler(s),
};
window.ppoNerf = api;
// what the overlay says about a live bundle
const live = { live: false, ended: false };

function fail(message) {
  api.error = message;
  $("loading").hidden = true;
  const box = $("error");
  box.textContent = message;
  box.hidden = false;
  console.error(message);
}

function sync(stats) {
  for (const k of ["frameMs", "samplesPerPixel", "sampler", "step", "width", "height", "interactiveMs", "renderScale",
    "accumulated", "frameBudgetMs", "overBudget", "frames", "timer"]) api[k] = stats[k];
  api.policyWeights = api.viewer.policyWeights;
  updateStats(stats);
}

const fmt = (x, d = 1) => (x === null || x === undefined ? "–" : x.toFixed(d));

function updateStats(s) {
  if (s.frameMs === null) return;
  const fps = s.frameMs ? 1000 / s.frameMs : 0;
  const phase = live.live ? " (training)" : live.ended ? " (training ended)" : "";
  const step = s.step === null ? "" : ` · step ${s.step}${phase}`;
  const refine = s.renderScale === null ? "" : s.renderScale < 1 ? ` · scale ${s.renderScale.toFixed(2)}`
    : ` · ${s.accumulated}/${s.accumulate} frames`;
  let text = `${fmt(s.frameMs)} ms · ${fps.toFixed(1)} fps · ${fmt(s.samplesPerPixel, 2)} samples/px\n` +
    `${s.sampler} · ${s.width}×${s.height}${refine}${step}\n` +
    `moving: ${fmt(s.interactiveMs)} ms (budget ${s.frameBudgetMs} ms, ${s.timer} timer)`;
  if (s.overBudget) text += `\nover budget even at the minimum scale ${s.minScale}`;
  $("stats").textContent = text;
  $("legend").hidden = !api.viewer.heat;
}

function setupPanel(viewer, opts) {
  const m = viewer.manifest;
  const sel = $("sampler");
  for (const mode of m.sampler.modes) sel.add(new Option(mode, mode));
  sel.value = viewer.sampler;
  sel.addEventListener("change", () => viewer.setSampler(sel.value));
  viewer.on("stats", () => { sel.value = viewer.sampler; });
  const scale = $("scale");
  scale.value = viewer.options.scale;
  $("scale-value").textContent = Number(viewer.options.scale).toFixed(2);
  scale.disabled = !!opts.fixed;
  scale.addEventListener("input", () => {
    viewer.setScale(Number(scale.value));
    $("scale-value").textContent = Number(scale.value).toFixed(2);
  });
  const budget = $("budget");
  budget.value = viewer.settings.budgetMs;
  budget.addEventListener("change", () => {
    const v = Number(budget.value);
    if (v > 0) viewer.setBudget(v);
  });
  const heat = $("heat");
  heat.checked = viewer.heat;
  heat.addEventListener("change", () => { viewer.setHeatmap(heat.checked); updateStats(viewer.stats); });
  $("save").addEventListener("click", () => {
    const a = document.createElement("a");
    a.href = viewer.snapshot();
    a.download = `ppo-nerf-${viewer.sampler}.png`;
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
  $("overlay").hidden = opts.overlay === false;
}

function main() {
  let opts;
  try {
    opts = parseHash(location.hash);
  } catch (e) {
    fail(e.message);
    return;
  }
  opts.fixed = opts.c2w !== undefined || opts.width !== undefined || opts.height !== undefined;
  if (opts.fixed) document.body.classList.add("fixed");
  const viewer = createViewer(canvas, "", {
    sampler: opts.sampler, c2w: opts.c2w, fovX: opts.fovX, fixed: opts.fixed, width: opts.width, height: opts.height,
    heatmap: opts.heatmap, scale: opts.scale, budgetMs: opts.budgetMs, minScale: opts.minScale, accumulate: opts.accumulate,
    policyBlock: opts.policyBlock, dilate: opts.dilate, transparent: opts.transparent, timer: opts.timer,
    policyWeights: opts.policy,
  });
  api.viewer = viewer;
  viewer.on("progress", ({ text, fraction }) => {
    $("loading-text").textContent = text;
    $("progress").value = fraction;
  });
  viewer.on("load", ({ manifest }) => {
    api.gpu = viewer.gpu;
    api.step = manifest.source?.step ?? null;
    if (opts.fixed) {
      canvas.style.width = `${canvas.width}px`;
      canvas.style.height = `${canvas.height}px`;
    }
    setupPanel(viewer, opts);
    if (manifest.live) {
      live.live = true;
      pollLive(viewer, (s) => { Object.assign(live, s); sync(viewer.stats); });
    }
  });
  viewer.on("frame", (s) => {
    if (api.firstFrameMs === null) api.firstFrameMs = performance.now();
    if (!api.ready) $("loading").hidden = true; // the preview frame is on screen: the rest is refinement
    sync(s);
  });
  viewer.on("stats", sync);
  viewer.on("ready", (s) => {
    sync(s);
    api.readyMs = performance.now();
    api.ready = true;
    $("loading").hidden = true;
  });
  viewer.on("error", ({ message }) => fail(message));
  window.addEventListener("hashchange", () => location.reload());
}

main();
