// The viewer as an ES module any page can embed:
//
//   import { createViewer } from "./viewer.js";
//   const viewer = createViewer(canvas, "bundle/", { budgetMs: 33, transparent: true });
//   viewer.on("ready", (stats) => ...);   // also "frame", "error", "progress", "load", "stats", "camera",
//                                         // "timing", "contextlost", "contextrestored"
//   await viewer.ready;                   // resolves at the first full-resolution frame, rejects on failure
//   viewer.orbit(dx, dy); viewer.setSampler("occupancy"); viewer.snapshot();
//
// It loads the bundle, owns the canvas's WebGL2 context, renders on demand through the scheduler (scheduler.js)
// and rebuilds everything on the GPU after a lost context. What a page shows around it (overlay, panel, the
// window.ppoNerf test hook) is main.js's.

import { OrbitControls, pinhole } from "./camera.js";
import { createContext, ViewerError } from "./gl.js";
import { fetchManifest, fetchWeights, Tensors } from "./loader.js";
import { checkKind, makeRenderer } from "./baked.js";
import { Scheduler } from "./scheduler.js";
import { FrameTargets, framePng } from "./targets.js";
import { GpuTimer, PixelReadback } from "./timing.js";

export const DEFAULTS = {
  sampler: null,          // "ppo" | "occupancy" | "uniform"; null: the bundle's own
  budgetMs: 33,           // frame-time budget while the camera moves
  minScale: 0.05,         // the smallest render scale a moving camera gets, however slow the GPU
  scale: 1,               // full resolution / canvas size (free view)
  accumulate: 8,          // frames averaged (jittered after the first) once the camera is still
  policyBlock: 1,         // PPO policy once per 1x1, 2x2 or 4x4 pixels
  dilate: 2,              // with blocks: 0 none, 1 the 3x3 blocks around, 2 also one interval along the ray
  transparent: false,     // the page shows through where the scene shows its background
  heatmap: false,         // samples-per-pixel heat map instead of the image
  c2w: null,              // camera-to-world (row-major 4x4); null: the bundle's default camera
  fovX: null,             // radians; null: the bundle's
  fixed: false,           // an exact camera: render width x height (default: the bundle's camera size)
  width: null,
  height: null,
  policyWeights: "auto",  // "auto" | "uniform" | "texture": where the policy's weights live on the GPU
  timer: "auto",          // "auto": GPU timer queries where present; "wall": wall-clock time always
  pixelRatio: null,       // canvas pixels per CSS pixel; null: window.devicePixelRatio
  controls: true,         // orbit / pan / zoom with mouse and touch
};

export function createViewer(canvas, bundleUrl = "./", options = {}) {
  return new Viewer(canvas, bundleUrl, options);
}

const base = (url) => (url.endsWith("manifest.json") ? url.slice(0, -"manifest.json".length)
  : url === "" || url.endsWith("/") ? url : `${url}/`);

export class Viewer extends EventTarget {
  constructor(canvas, bundleUrl, options) {
    super();
    this.canvas = canvas;
    this.bundleUrl = base(bundleUrl);
    // an option given as undefined keeps its default
    this.options = { ...DEFAULTS, ...Object.fromEntries(Object.entries(options).filter(([, v]) => v !== undefined)) };
    const o = this.options;
    this.settings = { budgetMs: o.budgetMs, minScale: o.minScale, accumulate: o.fixed && options.accumulate == null
      ? 1 : Math.max(1, Math.round(o.accumulate)), block: o.policyBlock, dilate: o.dilate, preview: !o.fixed };
    this.manifest = null;     // the manifest of the weights on screen
    this.tensors = null;      // kept on the CPU: a restored context needs them again
    this.gl = null;
    this.renderer = null;     // GPU resources of the bundle (null while the context is lost)
    this.targets = null;      // GPU resources of the canvas
    this.timer = null;        // GpuTimer, or null: wall-clock time
    this.readback = null;     // PixelReadback of samples per pixel
    this.scheduler = new Scheduler(this);
    this.controls = null;
    this.sampler = null;
    this.heat = !!o.heatmap;
    this.version = 0;         // bumped whenever the image on screen goes stale
    this.lost = false;        // the WebGL context is lost (until restored)
    this.polling = false;     // pollSoon() has a timer pending
    this.destroyed = false;
    this.isReady = false;
    this.error = null;
    this.gpu = null;          // the WebGL renderer string
    this.samplesPerPixel = null;
    this.last = { width: null, height: null }; // the size of the last finished frame
    this.timings = { start: performance.now(), firstFrame: null, ready: null }; // ms since the page's time origin
    this.listeners = [];      // [target, type, fn] to remove on destroy()
    this.resizeObserver = null;
    let resolve;
    let reject;
    this.ready = new Promise((res, rej) => { resolve = res; reject = rej; });
    this.ready.catch(() => {}); // an embedder listening to "error" only must not see an unhandled rejection
    this.settle = { resolve, reject };
    this.load();
  }

  /** on(type, fn): fn(detail) for each event of that type; returns a function that unsubscribes. */
  on(type, fn) {
    const h = (e) => fn(e.detail);
    this.addEventListener(type, h);
    return () => this.removeEventListener(type, h);
  }

  emit(type, detail) { this.dispatchEvent(new CustomEvent(type, { detail })); }

  listen(target, type, fn, opts) {
    target.addEventListener(type, fn, opts);
    this.listeners.push([target, type, fn]);
  }

  fail(e) {
    const message = e instanceof ViewerError ? e.message : `viewer failed: ${e.message}`;
    if (this.error) return;
    this.error = message;
    this.settle.reject(new ViewerError(message));
    this.emit("error", { message });
  }

  async load() {
    try {
      const m = await fetchManifest(this.bundleUrl);
      checkKind(m);
      const o = this.options;
      const sampler = o.sampler ?? m.sampler.kind;
      if (!m.sampler.modes.includes(sampler)) {
        throw new ViewerError(`sampler=${sampler} is not in this bundle (it has ${m.sampler.modes.join(", ")})`);
      }
      if (o.fixed) {
        o.width = o.width ?? m.camera.width;
        o.height = o.height ?? m.camera.height;
      }
      this.gl = createContext(this.canvas, { alpha: !!o.transparent });
      const dbg = this.gl.getExtension("WEBGL_debug_renderer_info");
      this.gpu = this.gl.getParameter(dbg ? dbg.UNMASKED_RENDERER_WEBGL : this.gl.RENDERER);
      const tensors = await this.fetchTensors(m);
      this.manifest = m;
      this.tensors = tensors;
      this.sampler = sampler;
      this.buildGpu();
      this.controls = new OrbitControls(o.c2w ?? m.camera.c2w, m.camera.target, m.camera.up);
      if (o.controls) this.controls.attach(this.canvas, () => this.cameraMoved());
      this.listen(this.canvas, "webglcontextlost", (e) => this.onContextLost(e));
      this.listen(this.canvas, "webglcontextrestored", () => this.onContextRestored());
      this.resize();
      if (typeof ResizeObserver !== "undefined") {
        this.resizeObserver = new ResizeObserver(() => this.resize());
        this.resizeObserver.observe(this.canvas);
      }
      this.emit("load", { manifest: m });
      requestAnimationFrame(() => this.loop());
    } catch (e) {
      this.fail(e);
    }
  }

  async fetchTensors(m) {
    const mib = (m.weights.bytes / 2 ** 20).toFixed(1);
    const buffer = await fetchWeights(m, this.bundleUrl,
      (p) => this.emit("progress", { text: `downloading weights.bin (${mib} MiB)`, fraction: p }));
    this.emit("progress", { text: "building textures and shaders…", fraction: 1 });
    return new Tensors(m, buffer);
  }

  /** Everything on the GPU, from the tensors kept on the CPU: at load and after a lost context. */
  buildGpu() {
    const gl = this.gl;
    this.renderer = makeRenderer(gl, this.manifest, this.tensors, { policyWeights: this.options.policyWeights });
    this.targets = new FrameTargets(gl);
    this.timer = GpuTimer.create(gl, this.options.timer);
    this.readback = new PixelReadback(gl);
  }

  loop() {
    if (this.destroyed || this.error) return;
    this.tick();
    requestAnimationFrame(() => this.loop());
  }

  tick() {
    if (this.destroyed || this.error || this.lost || !this.renderer) return;
    try {
      this.scheduler.tick();
    } catch (e) {
      this.fail(e instanceof ViewerError ? e : new ViewerError(`render failed: ${e.message}`));
    }
  }

  /** Polls the batch in flight every 2 ms until it is done (fence queries do not block: WebGL answers them from
   * what it last heard from the GPU), then lets the scheduler go on without waiting for an animation frame. */
  pollSoon() {
    if (this.polling) return;
    this.polling = true;
    const poll = () => {
      const batch = this.scheduler.batch;
      if (!batch || this.lost || this.destroyed) {
        this.polling = false;
        return;
      }
      if (batch.fence.done()) {
        this.polling = false;
        this.tick();
        return;
      }
      setTimeout(poll, 2);
    };
    setTimeout(poll, 2);
  }

  invalidate() { this.version++; }

  cameraMoved() {
    this.invalidate();
    this.emit("camera", { c2w: this.controls.c2w() });
  }

  // --- what the scheduler asks of its host -------------------------------------------------------------

  /** The full-resolution frame size: the exact camera's, or the canvas's at `scale`. */
  fullSize() {
    const o = this.options;
    if (o.fixed) return { width: o.width, height: o.height };
    return { width: Math.max(1, Math.round(this.canvas.width * o.scale)),
      height: Math.max(1, Math.round(this.canvas.height * o.scale)) };
  }

  camera(width, height) {
    return pinhole(this.controls.c2w(), width, height, this.options.fovX ?? this.manifest.camera.fov_x);
  }

  frameDone(info) {
    this.last = { width: info.width, height: info.height };
    if (this.timings.firstFrame === null) this.timings.firstFrame = performance.now();
    this.present();
    this.emit("frame", { ...info, ...this.stats });
  }

  frameTimed(info) { this.emit("timing", info); }

  sppDone(info) {
    this.samplesPerPixel = info.samplesPerPixel;
    if (!this.isReady && info.kind === "full" && info.version === this.version) {
      this.isReady = true;
      this.timings.ready = performance.now();
      this.settle.resolve(this);
      this.emit("ready", this.stats);
    }
    this.emit("stats", this.stats);
  }

  present() {
    if (!this.targets || this.lost) return;
    this.targets.present(this.canvas.width, this.canvas.height, { heat: this.heat, transparent: this.options.transparent,
      background: this.manifest.scene.background, maxSpp: this.manifest.sampler.n_bins });
  }

  // --- the public API ----------------------------------------------------------------------------------

  get stats() {
    const s = this.scheduler.stats;
    return { ...s, frameBudgetMs: this.settings.budgetMs, samplesPerPixel: this.samplesPerPixel, sampler: this.sampler,
      width: this.last.width, height: this.last.height, step: this.manifest?.source?.step ?? null,
      timer: this.timer ? "gpu" : "wall", minScale: this.settings.minScale, accumulate: this.settings.accumulate,
      policyBlock: this.settings.block, ready: this.isReady };
  }

  get samplers() { return this.manifest ? [...this.manifest.sampler.modes] : []; }

  get policyWeights() { return this.renderer?.policyWeights ?? null; }

  setSampler(s) {
    if (!this.manifest.sampler.modes.includes(s)) {
      throw new ViewerError(`sampler ${s} is not in this bundle (${this.manifest.sampler.modes.join(", ")})`);
    }
    this.sampler = s;
    this.invalidate();
  }

  setBudget(ms) {
    if (!(ms > 0)) throw new ViewerError(`frame budget ${ms} ms must be positive`);
    this.settings.budgetMs = ms;
    this.scheduler.scale = null;
    this.invalidate();
  }

  setScale(s) {
    this.options.scale = s;
    this.invalidate();
  }

  setAccumulate(n) {
    this.settings.accumulate = Math.max(1, Math.round(n));
    this.invalidate();
  }

  setPolicyBlock(block, dilate = this.settings.dilate) {
    if (![1, 2, 4].includes(block)) throw new ViewerError(`policy block ${block} must be 1, 2 or 4`);
    this.settings.block = block;
    this.settings.dilate = dilate;
    this.invalidate();
  }

  setHeatmap(on) {
    this.heat = !!on;
    this.present();
  }

  /** { c2w (row-major 4x4), fovX } of the camera. */
  getCamera() {
    return { c2w: this.controls.c2w(), fovX: this.options.fovX ?? this.manifest.camera.fov_x };
  }

  /** Moves the camera to c2w (row-major camera-to-world, OpenGL convention); orbiting then goes round the scene. */
  setCamera(c2w) {
    if (!Array.isArray(c2w) || c2w.length !== 16 || !c2w.every(Number.isFinite)) {
      throw new ViewerError("setCamera: c2w needs 16 finite numbers (row-major 4x4)");
    }
    this.controls.set([...c2w]);
    this.cameraMoved();
  }

  /** Orbits by dx, dy pixels of a drag (as the mouse does). */
  orbit(dx, dy) { this.controls.orbit(dx, dy); this.cameraMoved(); }

  pan(dx, dy) { this.controls.pan(dx, dy, this.canvas.clientHeight); this.cameraMoved(); }

  zoom(factor) { this.controls.zoom(factor); this.cameraMoved(); }

  /** PNG data URL of the frame on screen at its native size (synchronous: a read-back on request only). */
  snapshot() { return framePng(this.targets.readShown()); }

  /** Swaps in new weights (a live bundle's next export); throws, keeping the old ones, where they cannot show. */
  async replaceWeights(m) {
    const tensors = await this.fetchTensors(m);
    const renderer = makeRenderer(this.gl, m, tensors, { policyWeights: this.options.policyWeights });
    try {
      renderer.program(this.sampler); // a shader that does not compile is found here, not in the loop
    } catch (e) {
      renderer.dispose();
      throw e;
    }
    this.renderer.dispose();
    this.renderer = renderer;
    this.manifest = m;
    this.tensors = tensors;
    this.invalidate();
  }

  resize() {
    const c = this.canvas;
    const o = this.options;
    let w = o.width;
    let h = o.height;
    if (!o.fixed) {
      const dpr = o.pixelRatio ?? window.devicePixelRatio ?? 1;
      w = Math.max(1, Math.round(c.clientWidth * dpr));
      h = Math.max(1, Math.round(c.clientHeight * dpr));
    }
    if (c.width === w && c.height === h) return;
    c.width = w;
    c.height = h;
    this.present(); // a resized canvas is cleared: the old frame, stretched, until the new one
    this.invalidate();
  }

  onContextLost(e) {
    e.preventDefault(); // without it the browser never restores the context
    this.lost = true;
    this.scheduler.reset();
    this.renderer = null;
    this.targets = null;
    this.timer = null;
    this.readback = null;
    this.emit("contextlost", {});
  }

  onContextRestored() {
    try {
      this.buildGpu();
      this.lost = false;
      this.invalidate();
      this.emit("contextrestored", {});
    } catch (e) {
      this.fail(e);
    }
  }

  /** Frees the GPU resources and listeners; the canvas stays as it is. */
  destroy() {
    this.destroyed = true;
    this.scheduler.reset();
    this.resizeObserver?.disconnect();
    for (const [t, type, fn] of this.listeners) t.removeEventListener(type, fn);
    this.controls?.detach();
    if (!this.lost && this.gl) {
      this.renderer?.dispose();
      this.targets?.dispose();
      this.timer?.dispose();
      this.readback?.dispose();
    }
    this.gl?.getExtension("WEBGL_lose_context")?.loseContext();
  }
}
