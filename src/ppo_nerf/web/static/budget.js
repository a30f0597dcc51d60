// The frame-time budget, as arithmetic with no WebGL in it (tests/test_web_budget.py runs it under node):
// what a pixel of each pass and a whole frame cost on this GPU, the render scale that fits the budget while the camera moves,
// the tiles a frame is drawn in, how many of them one animation frame submits, and the jitter of
// accumulated frames.

/** Tile sides in pixels (policy blocks for the policy pass). Smaller tiles cost a draw call each for little
 * gain; larger ones on a slow GPU are draws that take seconds. */
export const TILE_SIDES = [16, 32, 64, 128, 256];
/** The tile side of a pass whose cost is not known yet: small, so that a slow GPU's first draw is short. */
export const FIRST_TILE = 32;
/** How far the scale must move (relative) before it changes: a frame-to-frame wobble would reallocate nothing
 * but would make the image swim. */
export const SCALE_HYSTERESIS = 0.1;

/** Milliseconds per pixel of each pass ("ppo/policy" per policy block, "<mode>/march" per pixel), learned from
 * timed batches of draws. */
export class CostModel {
  constructor() {
    this.msPerPx = new Map();
  }

  estimate(key) {
    return this.msPerPx.has(key) ? this.msPerPx.get(key) : null;
  }

  /** Estimated ms of `px` pixels of pass `key`, or null where the pass was never timed. */
  drawMs(key, px) {
    const e = this.estimate(key);
    return e === null ? null : e * px;
  }

  /**
   * A batch of draws (parts: [{ key, px }]) took `ms`. Passes never timed take what the known ones leave (at
   * least a tenth: timer granularity must not make a pass free); otherwise every pass in the batch moves
   * halfway towards the ratio measured / predicted.
   */
  observe(parts, ms) {
    const px = new Map();
    for (const p of parts) px.set(p.key, (px.get(p.key) ?? 0) + p.px);
    let known = 0;
    let unknownPx = 0;
    for (const [key, n] of px) {
      const e = this.estimate(key);
      if (e === null) unknownPx += n;
      else known += e * n;
    }
    const t = Math.max(ms, 1e-3);
    if (unknownPx > 0) {
      const rest = Math.max(t - known, 0.1 * t);
      for (const [key, n] of px) if (this.estimate(key) === null) this.msPerPx.set(key, rest / unknownPx);
      return;
    }
    if (known <= 0) return;
    // up at once, down slowly: tiles differ (background rows are cheap), and an estimate that a run of cheap
    // tiles pulled down would let the next batch of expensive ones run far over the budget
    const r = t / known;
    const ratio = r > 1 ? r : 1 + 0.25 * (r - 1);
    for (const key of px.keys()) this.msPerPx.set(key, this.estimate(key) * ratio);
  }
}

/**
 * Whole frames of one sampler mode (and policy block): ms = a + b * pixels, least squares over the last frames.
 * The fixed part a is what makes a slow GPU over budget at any scale: draw calls, passes over the canvas, and
 * on a CPU (SwiftShader) a tiny frame that one thread draws while a large one keeps every core busy.
 */
export class FrameModel {
  constructor(n = 24) {
    this.n = n;
    this.samples = new Map(); // key -> [[pixels, ms]]
  }

  observe(key, pixels, ms) {
    const s = this.samples.get(key) ?? [];
    s.push([pixels, ms]);
    if (s.length > this.n) s.shift();
    this.samples.set(key, s);
  }

  /** { a, b } of `key`, or null before its first frame. One frame size only: all of it per pixel (a = 0). */
  fit(key) {
    const s = this.samples.get(key);
    if (!s || !s.length) return null;
    const n = s.length;
    const mx = s.reduce((acc, [x]) => acc + x, 0) / n;
    const my = s.reduce((acc, [, y]) => acc + y, 0) / n;
    const sxx = s.reduce((acc, [x]) => acc + (x - mx) ** 2, 0);
    if (sxx <= 1e-9 * mx * mx * n) return { a: 0, b: my / Math.max(mx, 1) };
    const b = s.reduce((acc, [x, y]) => acc + (x - mx) * (y - my), 0) / sxx;
    if (b <= 0) return { a: 0, b: my / Math.max(mx, 1) }; // noise larger than the trend: no fixed part
    const a = my - b * mx;
    return a >= 0 ? { a, b } : { a: 0, b: s.reduce((acc, [x, y]) => acc + x * y, 0) / s.reduce((acc, [x]) => acc + x * x, 0) };
  }
}

/** The largest tile side whose draw stays within the budget at `msPerPx` (FIRST_TILE where unknown). */
export function tileSide(msPerPx, budgetMs) {
  if (msPerPx === null) return FIRST_TILE;
  const fit = Math.sqrt(budgetMs / msPerPx);
  let side = TILE_SIDES[0];
  for (const s of TILE_SIDES) if (s <= fit) side = s;
  return side;
}

/** Rectangles of at most side x side covering width x height, row by row from the bottom (GL's origin). */
export function tiles(width, height, side) {
  const out = [];
  for (let y = 0; y < height; y += side) {
    for (let x = 0; x < width; x += side) out.push({ x, y, w: Math.min(side, width - x), h: Math.min(side, height - y) });
  }
  return out;
}

/** The draws of one frame: the policy pass's tiles (PPO only; over the grid of blocks), then the marching pass's. */
export function planFrame({ mode, width, height, block }, costs, budgetMs) {
  const draws = [];
  const add = (pass, key, w, h) => {
    for (const t of tiles(w, h, tileSide(costs.estimate(key), budgetMs))) draws.push({ pass, key, ...t, px: t.w * t.h });
  };
  if (mode === "ppo") add("policy", "ppo/policy", Math.ceil(width / block), Math.ceil(height / block));
  add("march", `${mode}/march`, width, height);
  return draws;
}

/**
 * The draws one animation frame submits, from index `from`: as many as the budget holds by the estimates, and
 * at least one. A draw of a pass never timed goes alone, or ends the batch, so its cost is learned before more
 * of it is queued.
 */
export function takeBatch(draws, from, costs, budgetMs) {
  let i = from;
  let estimateMs = 0;
  while (i < draws.length) {
    const e = costs.drawMs(draws[i].key, draws[i].px);
    if (e === null) {
      if (i === from) i++;
      break;
    }
    if (i > from && estimateMs + e > budgetMs) break;
    estimateMs += e;
    i++;
  }
  return { end: i, estimateMs };
}

/** Predicted ms of a frame of `mode` as a function of its pixel count, { a, b } (ms = a + b * pixels): from whole
 * frames where some were finished, else from the passes' costs per pixel; null while nothing is known. */
export function frameCost(frames, costs, mode, block) {
  const fit = frames.fit(`${mode}/${block}`);
  if (fit) return fit;
  const march = costs.estimate(`${mode}/march`);
  if (march === null) return null;
  if (mode !== "ppo") return { a: 0, b: march };
  const policy = costs.estimate("ppo/policy");
  return policy === null ? null : { a: 0, b: march + policy / (block * block) };
}

/**
 * The render scale (of the full-resolution frame's sides) that holds the budget while the camera moves: the
 * pixel count goes with the scale squared. Clamped to [minScale, 1]: overBudget says that even minScale is
 * predicted over budget (nothing known yet: minScale, the safe guess).
 */
export function chooseScale({ cost, fullPixels, budgetMs, minScale, current = null }) {
  if (cost === null) return { scale: minScale, overBudget: false, predictedMs: null };
  const room = budgetMs - cost.a;
  let scale = room > 0 ? Math.sqrt(room / (Math.max(cost.b, 1e-12) * fullPixels)) : 0;
  const overBudget = scale < minScale;
  scale = Math.min(1, Math.max(minScale, scale));
  if (current !== null && Math.abs(scale - current) < SCALE_HYSTERESIS * current) scale = current;
  return { scale, overBudget, predictedMs: cost.a + cost.b * fullPixels * scale * scale };
}

/** Pixel size of a frame at `scale` of width x height (at least 1 x 1). */
export function scaledSize(width, height, scale) {
  return { width: Math.max(1, Math.round(width * scale)), height: Math.max(1, Math.round(height * scale)) };
}

/** The last `n` values and their median. */
export class MedianWindow {
  constructor(n) {
    this.n = n;
    this.values = [];
  }

  push(x) {
    this.values.push(x);
    if (this.values.length > this.n) this.values.shift();
  }

  clear() { this.values = []; }

  median() {
    if (!this.values.length) return null;
    const s = [...this.values].sort((a, b) => a - b);
    const mid = s.length >> 1;
    return s.length % 2 ? s[mid] : 0.5 * (s[mid - 1] + s[mid]);
  }
}

function halton(i, base) {
  let f = 1;
  let r = 0;
  for (let k = i; k > 0; k = Math.floor(k / base)) {
    f /= base;
    r += f * (k % base);
  }
  return r;
}

/** Sub-pixel offset of the k-th frame of an accumulation: none for the first (the exact frame), then the
 * Halton (2, 3) sequence over the pixel, which covers it evenly for any number of frames. */
export function jitter(k) {
  return k === 0 ? [0, 0] : [halton(k, 2) - 0.5, halton(k, 3) - 0.5];
}
