// Cameras: the URL's camera, pinhole intrinsics, and an orbit controller for mouse and touch.
// Convention (the dataset's): camera-to-world row-major, OpenGL frame (+x right, +y up, looks down -z).

const sub = (a, b) => [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
const add = (a, b) => [a[0] + b[0], a[1] + b[1], a[2] + b[2]];
const scale = (a, s) => [a[0] * s, a[1] * s, a[2] * s];
const dot = (a, b) => a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
const cross = (a, b) => [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
const norm = (a) => scale(a, 1 / Math.hypot(a[0], a[1], a[2]));

/** Parses `#c2w=16 numbers&w=W&h=H&fovx=RAD&sampler=...`, plus heatmap=1, overlay=0, scale=S (full resolution /
 * canvas), budget=MS, minscale=S, accum=N, block=1|2|4, dilate=0|1|2, transparent=1, timer=auto|wall and
 * policy=auto|uniform|texture. */
export function parseHash(hash) {
  const out = {};
  const params = new URLSearchParams(hash.replace(/^#/, ""));
  const num = (k) => {
    if (!params.has(k)) return undefined;
    const v = Number(params.get(k));
    if (!Number.isFinite(v)) throw new Error(`URL: ${k}=${params.get(k)} is not a number`);
    return v;
  };
  if (params.has("c2w")) {
    const vals = params.get("c2w").split(/[\s,]+/).filter(Boolean).map(Number);
    if (vals.length !== 16 || !vals.every(Number.isFinite)) {
      throw new Error(`URL: c2w needs 16 finite numbers (row-major 4x4), got ${vals.length}`);
    }
    out.c2w = vals;
  }
  for (const [k, name] of [["w", "width"], ["h", "height"]]) {
    const v = num(k);
    if (v !== undefined) {
      if (!(Number.isInteger(v) && v > 0 && v <= 8192)) throw new Error(`URL: ${k}=${v} must be an integer in 1..8192`);
      out[name] = v;
    }
  }
  const fov = num("fovx");
  if (fov !== undefined) {
    if (!(fov > 0 && fov < Math.PI)) throw new Error(`URL: fovx=${fov} must be in (0, pi) radians`);
    out.fovX = fov;
  }
  if (params.has("sampler")) out.sampler = params.get("sampler");
  if (params.has("policy")) {
    out.policy = params.get("policy");
    if (!["auto", "uniform", "texture"].includes(out.policy)) throw new Error(`URL: policy=${out.policy} must be auto, uniform or texture`);
  }
  if (params.has("heatmap")) out.heatmap = params.get("heatmap") === "1";
  if (params.has("overlay")) out.overlay = params.get("overlay") !== "0";
  const s = num("scale");
  if (s !== undefined) out.scale = Math.min(Math.max(s, 0.05), 2);
  const budget = num("budget");
  if (budget !== undefined) {
    if (!(budget > 0)) throw new Error(`URL: budget=${budget} must be a positive number of milliseconds`);
    out.budgetMs = budget;
  }
  const minScale = num("minscale");
  if (minScale !== undefined) {
    if (!(minScale > 0 && minScale <= 1)) throw new Error(`URL: minscale=${minScale} must be in (0, 1]`);
    out.minScale = minScale;
  }
  const accum = num("accum");
  if (accum !== undefined) {
    if (!(Number.isInteger(accum) && accum >= 1 && accum <= 1024)) throw new Error(`URL: accum=${accum} must be an integer in 1..1024`);
    out.accumulate = accum;
  }
  const block = num("block");
  if (block !== undefined) {
    if (![1, 2, 4].includes(block)) throw new Error(`URL: block=${block} must be 1, 2 or 4`);
    out.policyBlock = block;
  }
  const dilate = num("dilate");
  if (dilate !== undefined) {
    if (![0, 1, 2].includes(dilate)) throw new Error(`URL: dilate=${dilate} must be 0, 1 or 2`);
    out.dilate = dilate;
  }
  if (params.has("transparent")) out.transparent = params.get("transparent") === "1";
  if (params.has("timer")) {
    out.timer = params.get("timer");
    if (!["auto", "wall"].includes(out.timer)) throw new Error(`URL: timer=${out.timer} must be auto or wall`);
  }
  return out;
}

/** Pinhole camera at `width` x `height` with horizontal field of view `fovX` (principal point centred). */
export function pinhole(c2w, width, height, fovX) {
  const f = 0.5 * width / Math.tan(0.5 * fovX);
  return { c2w, width, height, fx: f, fy: f, cx: width / 2, cy: height / 2 };
}

/** Camera-to-world (row-major) of a camera at `eye` looking at `target` (as ppo_nerf.data.cameras.look_at). */
export function lookAt(eye, target, up) {
  const z = norm(sub(eye, target));
  let x = cross(up, z);
  if (Math.hypot(...x) < 1e-6) x = cross(Math.abs(z[1]) < 0.9 ? [0, 1, 0] : [1, 0, 0], z);
  x = norm(x);
  const y = cross(z, x);
  return [x[0], y[0], z[0], eye[0], x[1], y[1], z[1], eye[1], x[2], y[2], z[2], eye[2], 0, 0, 0, 1];
}

/** Orbit (left drag / one finger), pan (right or shift drag / two fingers), zoom (wheel / pinch). */
export class OrbitControls {
  constructor(c2w, target, up) {
    this.up = norm(up);
    this.sceneTarget = target;
    this.exact = null;
    this.target = null;
    this.radius = 1;
    this.azimuth = 0;
    this.elevation = 0;
    this.detach = () => {};
    this.set(c2w);
  }

  /** Moves the camera to c2w, shown as given until the user moves it; orbiting then goes round the point on
   * its view ray closest to the scene's centre. */
  set(c2w) {
    this.exact = c2w;
    const eye = [c2w[3], c2w[7], c2w[11]];
    const fwd = norm([-c2w[2], -c2w[6], -c2w[10]]);
    const dist = Math.max(dot(sub(this.sceneTarget, eye), fwd), 1e-3);
    this.target = add(eye, scale(fwd, dist));
    this.radius = dist;
    const rel = norm(sub(eye, this.target));
    const [e1, e2] = this.basis();
    this.azimuth = Math.atan2(dot(rel, e2), dot(rel, e1));
    this.elevation = Math.asin(Math.max(-1, Math.min(1, dot(rel, this.up))));
  }

  basis() {
    const u = this.up;
    const e1 = norm(Math.abs(u[0]) < 0.9 ? cross(u, [1, 0, 0]) : cross(u, [0, 1, 0]));
    return [e1, cross(u, e1)];
  }

  c2w() {
    if (this.exact) return this.exact;
    const [e1, e2] = this.basis();
    const ce = Math.cos(this.elevation);
    const dir = add(add(scale(e1, ce * Math.cos(this.azimuth)), scale(e2, ce * Math.sin(this.azimuth))),
      scale(this.up, Math.sin(this.elevation)));
    return lookAt(add(this.target, scale(dir, this.radius)), this.target, this.up);
  }

  orbit(dx, dy) {
    this.exact = null;
    this.azimuth -= dx * 0.01;
    this.elevation = Math.max(-1.55, Math.min(1.55, this.elevation + dy * 0.01));
  }

  pan(dx, dy, viewHeight) {
    const m = this.c2w();
    this.exact = null;
    const k = this.radius / Math.max(viewHeight, 1);
    const right = [m[0], m[4], m[8]];
    const upv = [m[1], m[5], m[9]];
    this.target = add(this.target, add(scale(right, -dx * k), scale(upv, dy * k)));
  }

  zoom(factor) {
    this.exact = null;
    this.radius = Math.max(1e-3, this.radius * factor);
  }

  /** Wires pointer and wheel events of `el`; onChange() after every move. Sets this.detach, which unwires them. */
  attach(el, onChange) {
    const pointers = new Map();
    let last = null;
    const centroid = () => {
      const ps = [...pointers.values()];
      const c = ps.reduce((a, p) => [a[0] + p.x / ps.length, a[1] + p.y / ps.length], [0, 0]);
      const spread = ps.length > 1 ? Math.hypot(ps[0].x - ps[1].x, ps[0].y - ps[1].y) : 0;
      return { c, spread };
    };
    const handlers = {
      contextmenu: (e) => e.preventDefault(),
      pointerdown: (e) => {
        el.setPointerCapture(e.pointerId);
        pointers.set(e.pointerId, { x: e.clientX, y: e.clientY, button: e.button, shift: e.shiftKey });
        last = centroid();
      },
      pointermove: (e) => {
        if (!pointers.has(e.pointerId)) return;
        const p = pointers.get(e.pointerId);
        p.x = e.clientX;
        p.y = e.clientY;
        const now = centroid();
        const dx = now.c[0] - last.c[0];
        const dy = now.c[1] - last.c[1];
        if (pointers.size >= 2) {
          if (last.spread > 0 && now.spread > 0) this.zoom(last.spread / now.spread);
          this.pan(dx, dy, el.clientHeight);
        } else if (p.button === 2 || p.button === 1 || p.shift) {
          this.pan(dx, dy, el.clientHeight);
        } else {
          this.orbit(dx, dy);
        }
        last = now;
        onChange();
      },
      pointerup: (e) => { pointers.delete(e.pointerId); last = centroid(); },
      wheel: (e) => {
        e.preventDefault();
        this.zoom(Math.exp(Math.sign(e.deltaY) * Math.min(Math.abs(e.deltaY), 100) * 0.002));
        onChange();
      },
    };
    handlers.pointercancel = handlers.pointerup;
    this.detach();
    for (const [type, fn] of Object.entries(handlers)) el.addEventListener(type, fn, type === "wheel" ? { passive: false } : undefined);
    this.detach = () => {
      for (const [type, fn] of Object.entries(handlers)) el.removeEventListener(type, fn);
      this.detach = () => {};
    };
  }
}
