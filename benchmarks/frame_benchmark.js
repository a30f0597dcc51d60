// The frame-time benchmark, injected into the viewer's page by benchmarks/browser_frame_time.py (a script tag):
// it is a measurement of the viewer, not part of it, so the shipped viewer carries none of it.
//
//   await window.ppoNerfFrameBenchmark(n, sampler?)
//     n whole full-resolution frames of the current camera, after what is in flight and a one-pixel warm-up draw
//     per pass, each drawn at once and waited for with a one-pixel read-back; resolves to {sampler, medianMs,
//     meanMs, framesMs, samplesPerPixel, width, height}. The last frame stays on screen, as the exact frame of
//     this camera.
//
// It drives ppoNerf.viewer (viewer.js) and its scheduler (scheduler.js) through their fields: while it runs the
// scheduler's tick only finishes the batch in flight and submits nothing.

(() => {
  const nextFrame = () => new Promise((r) => requestAnimationFrame(r));

  /** Waits for the GPU to finish the work frame: a one-pixel read-back of it. */
  function syncWork(targets) {
    const gl = targets.gl;
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, targets.work.fb);
    gl.readPixels(0, 0, 1, 1, gl.RGBA, gl.UNSIGNED_BYTE, new Uint8Array(4));
    gl.bindFramebuffer(gl.READ_FRAMEBUFFER, null);
  }

  /** Mean alpha of a read-back frame: the samples per pixel the marching pass wrote there (timing.js's meanAlpha). */
  function meanAlpha(frame) {
    let sum = 0;
    for (let i = 3; i < frame.pixels.length; i += 4) sum += frame.pixels[i];
    return sum / (frame.width * frame.height);
  }

  /** Every pass of the current sampler on one pixel, waited for: compiling programs is then not in a timed frame. */
  function warmUp(s) {
    const host = s.host;
    const full = host.fullSize();
    host.targets.ensure(full.width, full.height);
    const cam = host.camera(full.width, full.height);
    for (const pass of host.sampler === "ppo" ? ["policy", "march"] : ["march"]) {
      host.renderer.draw({ pass, x: 0, y: 0, w: 1, h: 1 }, cam, host.sampler, host.targets, s.frameOpts());
    }
    syncWork(host.targets);
  }

  /** One whole full-resolution frame, its tiles as the scheduler plans them, drawn now and waited for: its ms. */
  function drawNow(s) {
    const host = s.host;
    const full = host.fullSize();
    host.targets.ensure(full.width, full.height);
    const job = s.newJob("full");
    s.job = null;
    const t0 = performance.now();
    for (const d of job.draws) host.renderer.draw(d, job.cam, job.mode, host.targets, job.opts);
    syncWork(host.targets);
    const ms = performance.now() - t0;
    host.targets.accumulate(full.width, full.height, true);
    s.shown = { version: host.version, kind: "full", scale: 1 };
    s.version = host.version;
    s.lastFrameMs = ms;
    return ms;
  }

  async function frames(s, n) {
    // the loop still finishes the batch in flight (its timer, its fence), but starts nothing new
    s.tick = function () {
      this.pollTimer();
      if (this.batch && this.batch.fence.done()) this.finishBatch(performance.now());
      this.pollReadback();
    };
    try {
      while (s.batch) await nextFrame();
      warmUp(s);
      const framesMs = [];
      for (let i = 0; i < n; i++) {
        framesMs.push(drawNow(s));
        await new Promise((r) => setTimeout(r, 0));
      }
      return framesMs;
    } finally {
      delete s.tick;
    }
  }

  window.ppoNerfFrameBenchmark = async (n = 10, sampler = null) => {
    const viewer = window.ppoNerf.viewer;
    if (sampler) viewer.setSampler(sampler);
    const framesMs = await frames(viewer.scheduler, n);
    viewer.present();
    const full = viewer.fullSize();
    viewer.last = full;
    viewer.samplesPerPixel = meanAlpha(viewer.targets.readShown());
    const sorted = [...framesMs].sort((a, b) => a - b);
    const mid = sorted.length >> 1;
    const medianMs = sorted.length % 2 ? sorted[mid] : 0.5 * (sorted[mid - 1] + sorted[mid]);
    viewer.emit("stats", viewer.stats);
    return { sampler: viewer.sampler, medianMs, meanMs: framesMs.reduce((a, b) => a + b, 0) / n, framesMs,
      samplesPerPixel: viewer.samplesPerPixel, width: full.width, height: full.height };
  };
})();
