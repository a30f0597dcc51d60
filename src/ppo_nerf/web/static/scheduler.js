// What the GPU draws next, one animation frame at a time, within the frame-time budget.
//
//   camera moving    "interactive" frames at the scale that holds the budget (budget.js), each finished before
//                    the next starts, so a slow GPU still shows the camera moving
//   camera still     a "full" frame at full resolution (the exact, un-jittered one), then "jitter" frames
//                    averaged into it (targets.js) up to settings.accumulate; a camera move drops them
//
// Every frame is a list of tiles (budget.planFrame); each animation frame submits as many as the budget holds,
// then a fence. Nothing waits for the GPU: the next animation frame looks at the fence and submits more only
// once it is signalled, so one budget's worth of work is queued at a time and a long refinement never holds
// up the next camera move by more than that. Batches are timed with GPU timer queries where the GPU has them,
// else from submission to the fence. Between animation frames the fence is also polled every few ms
// (host.pollSoon), so a batch that ends early is followed at once, not at the next animation frame.

import { chooseScale, CostModel, frameCost, FrameModel, jitter, MedianWindow, planFrame, scaledSize, takeBatch } from "./budget.js";
import { Fence, meanAlpha } from "./timing.js";

/** A moved camera counts as still after this long without a move: a refinement started between two pointer
 * events would only be dropped at the next. */
export const REST_MS = 120;
/** Samples per pixel are read back at most this often while the camera moves. */
export const SPP_EVERY_MS = 250;

export class Scheduler {
  /**
   * host: { gl, renderer, targets, timer (GpuTimer or null), readback (PixelReadback), settings: { budgetMs,
   * minScale, accumulate, block, dilate, preview }, version (changes whenever the image is stale), sampler,
   * fullSize() -> { width, height }, camera(width, height) -> pinhole camera, frameDone(info), frameTimed(info),
   * sppDone(info), pollSoon() (tick() again shortly) }
   */
  constructor(host) {
    this.host = host;
    this.costs = new CostModel();        // per pass, for tiles and batches; survives resets (the GPU is the same)
    this.frameModel = new FrameModel();  // per whole frame, for the interactive scale
    this.interactive = new MedianWindow(15); // ms of the last interactive frames
    this.job = null;          // the frame being drawn (see newJob)
    this.batch = null;        // the draws in flight: { job, parts, fence, submitMs }
    this.shown = null;        // { version, kind, scale } of the frame on screen, null before the first
    this.version = null;      // host.version as last seen
    this.lastChange = -Infinity; // performance.now() when host.version last changed
    this.lastSpp = -Infinity;    // performance.now() of the last samples-per-pixel read-back
    this.scale = null;        // the interactive scale last chosen
    this.overBudget = false;  // the minimum scale was predicted over budget
    this.lastFrameMs = null;  // time of the last finished frame (GPU time where timed)
    this.frames = 0;          // frames finished
  }

  /** Forgets the frame in flight (a resize, a lost context); nothing is on screen afterwards. */
  reset() {
    this.batch?.fence.dispose();
    this.batch = null;
    this.job = null;
    this.shown = null;
    this.scale = null;
    this.host.readback?.cancel();
  }

  get stats() {
    const shown = this.shown;
    return {
      frameMs: this.lastFrameMs, interactiveMs: this.interactive.median(), renderScale: shown ? shown.scale : null,
      accumulated: shown && shown.kind !== "interactive" ? this.host.targets.count : 0, overBudget: this.overBudget,
      phase: !this.job ? "idle" : this.job.kind, frames: this.frames,
    };
  }

  tick() {
    const host = this.host;
    const now = performance.now();
    if (host.version !== this.version) {
      this.version = host.version;
      this.lastChange = now;
    }
    this.pollTimer();
    if (this.batch) {
      if (!this.batch.fence.done()) return;
      this.finishBatch(performance.now());
    }
    this.pollReadback();
    // a still frame of a camera that has moved on is not worth finishing; an interactive one is (else a slow GPU
    // would start one after another and finish none)
    if (this.job && this.job.kind !== "interactive" && this.job.version !== this.version) this.job = null;
    if (!this.job) this.job = this.nextJob(now);
    if (this.job) this.submit();
  }

  nextJob(now) {
    const host = this.host;
    const full = host.fullSize();
    const t = host.targets;
    if (t.width !== full.width || t.height !== full.height) {
      t.ensure(full.width, full.height);
      this.shown = null;
    }
    const s = this.shown;
    if (!s) return this.newJob(host.settings.preview ? "interactive" : "full");
    if (s.version !== this.version) return this.newJob("interactive");
    if (s.kind === "interactive") return now - this.lastChange >= REST_MS ? this.newJob("full") : null;
    return t.count < host.settings.accumulate ? this.newJob("jitter") : null;
  }

  newJob(kind) {
    const host = this.host;
    const set = host.settings;
    const mode = host.sampler;
    const full = host.fullSize();
    let scale = 1;
    if (kind === "interactive") {
      const c = chooseScale({ cost: frameCost(this.frameModel, this.costs, mode, set.block), fullPixels: full.width * full.height,
        budgetMs: set.budgetMs, minScale: Math.min(set.minScale, 1), current: this.scale });
      this.scale = c.scale;
      this.overBudget = c.overBudget;
      scale = c.scale;
    }
    const { width, height } = scale === 1 ? full : scaledSize(full.width, full.height, scale);
    const cam = host.camera(width, height);
    const k = kind === "jitter" ? host.targets.count : 0;
    const job = { kind, version: this.version, mode, cam, width, height, scale, draws: null, next: 0,
      opts: { ...this.frameOpts(), jitter: jitter(k) },
      wallMs: 0, gpuMs: 0, gpuPending: 0, gpuSpoiled: false, done: false, recorded: false };
    job.draws = planFrame({ mode, width, height, block: job.opts.block }, this.costs, set.budgetMs);
    return job;
  }

  submit() {
    const host = this.host;
    const job = this.job;
    const { end } = takeBatch(job.draws, job.next, this.costs, host.settings.budgetMs);
    const parts = job.draws.slice(job.next, end).map((d) => ({ key: d.key, px: d.px }));
    const batch = { job, parts, fence: null, submitMs: performance.now() };
    host.timer?.begin(batch);
    for (let i = job.next; i < end; i++) host.renderer.draw(job.draws[i], job.cam, job.mode, host.targets, job.opts);
    host.timer?.end();
    if (host.timer) job.gpuPending++;
    job.next = end;
    batch.fence = new Fence(host.gl);
    this.batch = batch;
    host.pollSoon();
  }

  finishBatch(now) {
    const { job, parts, submitMs } = this.batch;
    this.batch = null;
    const ms = now - submitMs;
    job.wallMs += ms;
    if (!this.host.timer) this.costs.observe(parts, ms);
    if (job.next < job.draws.length) return;
    job.done = true;
    if (this.job === job) this.job = null;
    if (job.version !== this.version && job.kind !== "interactive") return;
    this.finishFrame(job, now);
  }

  finishFrame(job, now) {
    const host = this.host;
    const asFull = job.kind === "interactive" && job.scale === 1; // the same frame a refinement would draw
    const kind = asFull ? "full" : job.kind;
    host.targets.accumulate(job.width, job.height, kind !== "jitter");
    this.shown = { version: job.version, kind, scale: job.scale };
    this.frames++;
    this.recordTime(job);
    const info = { kind, scale: job.scale, width: job.width, height: job.height, wallMs: job.wallMs,
      accumulated: kind === "interactive" ? 0 : host.targets.count };
    host.frameDone(info);
    const wantSpp = kind === "full" || (kind === "interactive" && now - this.lastSpp >= SPP_EVERY_MS);
    if (wantSpp) {
      if (kind === "full") host.readback.cancel(); // the statistics of the exact frame matter most
      host.targets.bindShownForRead();
      if (host.readback.start(job.width, job.height, { ...info, version: job.version })) this.lastSpp = now;
      host.gl.bindFramebuffer(host.gl.READ_FRAMEBUFFER, null);
    }
  }

  /** A finished frame's time goes to the statistics once it is known: at the fence (wall clock) or when the last
   * of its timer queries has come back. */
  recordTime(job) {
    if (!job.done || job.gpuPending > 0 || job.recorded) return;
    job.recorded = true;
    const gpu = !!this.host.timer && !job.gpuSpoiled;
    const ms = gpu ? job.gpuMs : job.wallMs;
    this.lastFrameMs = ms;
    if (job.kind === "interactive") this.interactive.push(ms);
    this.frameModel.observe(`${job.mode}/${job.opts.block}`, job.width * job.height, ms);
    this.host.frameTimed({ kind: job.kind, ms, clock: gpu ? "gpu" : "wall", wallMs: job.wallMs, scale: job.scale,
      width: job.width, height: job.height, draws: job.draws.length });
  }

  pollTimer() {
    const timer = this.host.timer;
    if (!timer) return;
    for (const { tag: batch, ms } of timer.poll()) {
      const job = batch.job;
      job.gpuPending--;
      if (ms === null) job.gpuSpoiled = true;
      else {
        job.gpuMs += ms;
        this.costs.observe(batch.parts, ms);
      }
      if (job.done && (job.version === this.version || job.kind === "interactive")) this.recordTime(job);
    }
  }

  pollReadback() {
    const frame = this.host.readback.poll();
    if (frame) this.host.sppDone({ ...frame.tag, samplesPerPixel: meanAlpha(frame) });
  }

  frameOpts() {
    const set = this.host.settings;
    return { block: this.host.sampler === "ppo" ? set.block : 1, dilate: set.dilate, jitter: jitter(0) };
  }
}
