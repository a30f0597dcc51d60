"""The WebGL2 viewer in headless Chromium, one bundle, one browser session, medians:

    python benchmarks/browser_frame_time.py --run RUN [--size 400] [--budget 33] [--output JSON] [--gpu]
    python benchmarks/browser_frame_time.py --run RUN --with-baked [--bake-resolution 256] ...

A baked bundle (``--bundle`` of kind baked) is timed with its own pass, its PyTorch reference the baked
march. ``--with-baked`` exports both kinds from ``--run`` and times the baked pass in the same rounds as
the neural samplers, in the same browser and from the same camera, so their ratio is taken in one run;
the drag runs on both.

- bundle bytes, raw and gzipped (-6, what a compressing static host sends), per file and in all;
- time to first frame: navigation -> first frame on screen and -> `ready`, for the exact camera (one
  full-resolution frame) and for the free view (a reduced-resolution preview first);
- steady full-resolution frame time at SIZE x SIZE per sampler (frame_benchmark.js, injected: every tile of a frame,
  then a one-pixel read-back that waits for the GPU), in rounds that alternate the samplers (uniform: first
  round only), with PSNR and samples per pixel against the PyTorch renderer of the same bundle;
- the policy once per 2x2 / 4x4 block (--blocks): frame time and PSNR against PyTorch's per-pixel policy;
- interactive frame time during a scripted drag in the free view at SIZE x SIZE: each frame drawn while the
  camera moves (GPU timer queries where Chromium has them), which should stay within 1.5x the budget.

--gpu runs Chromium on the GPU (hardware ANGLE, benchmarks/gpu_browser_protocol.sh) instead of SwiftShader;
the JSON says which renderer took each number. Writes JSON (--output) and prints markdown tables.
"""

from __future__ import annotations

import argparse
import contextlib
import gzip
import io
import json
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parent))
sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "tests"))  # the Playwright driver: tests/headless.py
from headless import camera_hash, chromium_path, open_browser, open_viewer  # noqa: E402
from shader_cost import at_800x800_60fps, baked_cost, field_cost, pixel_cost, policy_cost  # noqa: E402

from ppo_nerf.eval.metrics import psnr  # noqa: E402
from ppo_nerf.eval.render import render_view, single_camera  # noqa: E402
from ppo_nerf.web.bake import BakeConfig  # noqa: E402
from ppo_nerf.web.baked_bundle import export_baked_run, load_baked  # noqa: E402
from ppo_nerf.web.baked_render import render_baked  # noqa: E402
from ppo_nerf.web.bundle import load_bundle, read_manifest  # noqa: E402
from ppo_nerf.web.export import export_run  # noqa: E402
from ppo_nerf.web.server import BundleServer  # noqa: E402

FRAME_BENCHMARK = Path(__file__).resolve().parent / "frame_benchmark.js"
"""The frame-time benchmark, injected into the page: the shipped viewer carries no benchmark code."""

STATE = "() => { const s = {...ppoNerf}; delete s.viewer; return JSON.parse(JSON.stringify(s)); }"


def bundle_bytes(bundle: Path) -> dict:
    files = {}
    for f in sorted(bundle.iterdir()):
        if f.is_file():
            data = f.read_bytes()
            files[f.name] = {"raw": len(data), "gzip": len(gzip.compress(data, 6))}
    return {"files": files, "raw": sum(v["raw"] for v in files.values()), "gzip": sum(v["gzip"] for v in files.values())}


def chromium_version(path: str) -> str:
    try:
        return subprocess.run([path, "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    except Exception:  # noqa: BLE001 (a version string is nice to have)
        return "unknown"


def is_software(renderer: str) -> bool:
    return any(k in renderer for k in ("SwiftShader", "llvmpipe", "softpipe", "Software"))


def probe_renderer(gpu: bool) -> str:
    """The WebGL renderer string a page gets (no bundle needed)."""
    with open_browser(gpu=gpu) as browser:
        page = browser.new_page()
        page.set_content("<canvas></canvas>")
        return page.evaluate("""() => { const gl = document.querySelector('canvas').getContext('webgl2');
          if (!gl) return 'no WebGL2'; const d = gl.getExtension('WEBGL_debug_renderer_info');
          return gl.getParameter(d ? d.UNMASKED_RENDERER_WEBGL : gl.RENDERER); }""")


def median(xs):
    return statistics.median(xs) if xs else None


class Reference:
    """PyTorch renders of the bundle's default camera, one per sampler mode, made once."""

    def __init__(self, bundle: Path, m: dict, n: int):
        self.bundle, self.m, self.n, self.cache = bundle, m, n, {}

    def __call__(self, mode: str):
        if mode not in self.cache:
            cam = single_camera(torch.tensor(self.m["camera"]["c2w"]).view(4, 4), self.n, self.n, self.m["camera"]["fov_x"])
            if mode == "baked":
                out = render_baked(load_baked(self.bundle)[1], cam, 0)
            else:
                _, model = load_bundle(self.bundle, mode)
                out = render_view(model, cam, 0, model.space, torch.tensor(self.m["scene"]["background"]))
            self.cache[mode] = ((out["rgb"].numpy() * 255 + 0.5).astype(np.uint8),
                                float(out["samples_per_ray"].float().mean()),
                                *((float(out["hits_per_ray"].mean()), float(out["iterations_per_ray"].mean()),
                                   float(out["checks_per_ray"].mean())) if mode == "baked" else (0.0, None, 0.0)))
        return self.cache[mode]


def frame_benchmark(page, frames: int, sampler: str, timeout_s: float) -> dict:
    """``frames`` whole frames of ``sampler`` timed in the page by frame_benchmark.js (injected on first use)."""
    page.page.set_default_timeout(timeout_s * 1000)
    if not page.page.evaluate("() => typeof window.ppoNerfFrameBenchmark === 'function'"):
        page.page.add_script_tag(content=FRAME_BENCHMARK.read_text())
    return page.page.evaluate("([n, s]) => ppoNerfFrameBenchmark(n, s)", [frames, sampler])


def compare(page, ref, mode: str) -> dict:
    import imageio.v2 as imageio

    img = imageio.imread(io.BytesIO(page.snapshot_png()))[..., :3]
    want, spp, *_ = ref(mode)
    return {"psnr_vs_pytorch": float(psnr(torch.from_numpy(img / 255.0), torch.from_numpy(want / 255.0))),
            "pytorch_samples_per_pixel": spp}


def cost_of(m: dict, sampler: str, spp: float, hits: float = 0.0, iterations=None, checks: float = 0.0) -> dict:
    """``hits``, ``iterations``, ``checks``: the baked bundle's occupied samples per pixel (each adds the sheen),
    its march's steps and its skips' landing checks, from the PyTorch reference."""
    return baked_cost(m, spp, hits, iterations, checks) if sampler == "baked" else pixel_cost(m, sampler, spp)


def steady(targets, args) -> list[dict]:
    """``targets``: (page, manifest, reference, sampler) each; their frames timed in alternating rounds."""
    # Rounds alternate the samplers so that a drift of the (shared, noisy) machine hits them alike; the slow
    # uniform sampler runs in the first round only. Each sampler's last frame is compared with PyTorch as soon as
    # it is drawn (frame_benchmark.js leaves it on screen).
    samplers = [t[3] for t in targets]
    frames_ms: dict[str, list] = {s: [] for s in samplers}
    spp: dict[str, float] = {}
    checks: dict[str, dict] = {}
    for rnd in range(args.rounds):
        for page, _, ref, s in targets:
            last = args.rounds - 1 if s != "uniform" else 0
            if rnd > last:
                continue
            r = frame_benchmark(page, args.uniform_frames if s == "uniform" else args.frames, s, timeout_s=7200)
            frames_ms[s] += r["framesMs"]
            spp[s] = r["samplesPerPixel"]
            if rnd == last:
                checks[s] = compare(page, ref, s)
            print(f"round {rnd + 1}: {s:10s} median {r['medianMs']:9.1f} ms, {r['samplesPerPixel']:.2f} samples/px", flush=True)
    results = []
    for _, m, ref, s in targets:
        cost = cost_of(m, s, spp[s], *ref(s)[2:])
        results.append({"sampler": s, "frames": len(frames_ms[s]), "median_ms": median(frames_ms[s]),
                        "frames_ms": frames_ms[s], "samples_per_pixel": spp[s], **checks[s],
                        "fetches_per_pixel": cost["fetches"], "macs_per_pixel": cost["macs"],
                        "policy_weight_reads_per_pixel": cost["policy_weight_reads"],
                        "at_800x800_60fps": at_800x800_60fps(cost)})
    return results


def blocks(page, ref, variants, args) -> list[dict]:
    """The policy per block, alternating with the per-pixel policy in each round."""
    out = {v: {"frames_ms": []} for v in [(1, 0)] + variants}
    for rnd in range(args.block_rounds):
        for b, d in out:
            page.page.evaluate("([b, d]) => ppoNerf.viewer.setPolicyBlock(b, d)", [b, d])
            r = frame_benchmark(page, args.block_frames, "ppo", timeout_s=7200)
            out[(b, d)]["frames_ms"] += r["framesMs"]
            out[(b, d)]["samples_per_pixel"] = r["samplesPerPixel"]
            if rnd == args.block_rounds - 1:
                out[(b, d)].update(compare(page, ref, "ppo"))
            print(f"round {rnd + 1}: ppo block {b} dilate {d}: median {r['medianMs']:9.1f} ms, "
                  f"{r['samplesPerPixel']:.2f} samples/px", flush=True)
    page.page.evaluate("() => ppoNerf.viewer.setPolicyBlock(1, 2)")
    base = median(out[(1, 0)]["frames_ms"])
    return [{"block": b, "dilate": d, "median_ms": median(v["frames_ms"]), "over_per_pixel": median(v["frames_ms"]) / base,
             **v} for (b, d), v in out.items()]


DRAG_RECORDER = """() => { window.__drag = { timings: [], frames: [], start: null, end: null };
  const v = ppoNerf.viewer;
  v.on('timing', (t) => __drag.timings.push({ ...t, t: performance.now() }));
  v.on('frame', (f) => __drag.frames.push({ kind: f.kind, scale: f.renderScale, t: performance.now() })); }"""


def interactive(browser, srv, n, args, min_scale) -> dict:
    """The free view at n x n: a scripted drag of --drag-seconds, a mouse move every 16 ms."""
    frag = f"#scale=1&accum=1&budget={args.budget:g}" + (f"&minscale={min_scale:g}" if min_scale else "")
    page = open_viewer(browser, srv.url + "index.html" + frag, viewport=(n, n))
    p = page.page
    try:
        page.wait_ready(7200)
        first = p.evaluate(STATE)
        p.evaluate(DRAG_RECORDER)
        p.evaluate("() => { document.getElementById('panel').hidden = true; }")  # the drag is on the canvas
        p.evaluate("() => { __drag.start = performance.now(); }")
        p.mouse.move(n * 0.3, n * 0.5)
        p.mouse.down()
        moves = int(args.drag_seconds * 1000 / 16)
        for i in range(moves):
            p.mouse.move(n * 0.3 + 3 * (i % 60), n * 0.5 + 0.5 * (i % 20))
            p.wait_for_timeout(16)
        p.mouse.up()
        p.evaluate("() => { __drag.end = performance.now(); }")
        p.wait_for_timeout(2000)  # the timer queries of the last frames come back
        rec = p.evaluate("() => __drag")
        state = p.evaluate(STATE)
        state["viewer_min_scale"] = p.evaluate("() => ppoNerf.viewer.settings.minScale")
    finally:
        p.close()
    during = [t for t in rec["timings"] if t["kind"] == "interactive" and rec["start"] <= t["t"]]
    shown = [f["t"] for f in rec["frames"] if f["kind"] == "interactive" and rec["start"] <= f["t"] <= rec["end"]]
    print(f"drag: {len(shown)} frames shown in {(rec['end'] - rec['start']) / 1000:.1f} s, {len(during)} timed", flush=True)
    ms = [t["ms"] for t in during]
    med = median(ms)
    return {"size": [n, n], "budget_ms": args.budget, "min_scale": state["viewer_min_scale"],
            "drag_seconds": args.drag_seconds, "mouse_moves": moves,
            "frames": len(ms), "median_ms": med, "p90_ms": float(np.percentile(ms, 90)) if ms else None,
            "max_ms": max(ms) if ms else None, "clock": during[0]["clock"] if during else None,
            "median_wall_ms": median([t["wallMs"] for t in during]),
            "frames_ms": ms, "scales": [t["scale"] for t in during], "median_scale": median([t["scale"] for t in during]),
            "median_interval_ms": median(list(np.diff(shown))) if len(shown) > 1 else None,
            "viewer_interactive_ms": state["interactiveMs"], "over_budget_at_min_scale": state["overBudget"],
            "within_1_5x_budget": med is not None and med <= 1.5 * args.budget,
            "free_view_first_frame_ms": first["firstFrameMs"], "free_view_ready_ms": first["readyMs"]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group()
    src.add_argument("--run", type=Path)
    src.add_argument("--bundle", type=Path)
    ap.add_argument("--size", type=int, default=400, help="frame width = height in pixels")
    ap.add_argument("--samplers", default="ppo,occupancy,uniform")
    ap.add_argument("--frames", type=int, default=3, help="timed frames per sampler and round")
    ap.add_argument("--rounds", type=int, default=2, help="rounds over the samplers (uniform: first round only)")
    ap.add_argument("--uniform-frames", type=int, default=1, help="timed frames of the (slow) uniform sampler")
    ap.add_argument("--blocks", default="2:1,2:2,4:1,4:2", help="policy block:dilate variants ('' for none)")
    ap.add_argument("--block-frames", type=int, default=2, help="timed frames per block variant and round")
    ap.add_argument("--block-rounds", type=int, default=1, help="rounds over the block variants (with 1x1 in each)")
    ap.add_argument("--budget", type=float, default=33.0, help="frame-time budget of the drag, ms")
    ap.add_argument("--min-scales", default="", help="comma-separated minimum scales, one drag each (default: one "
                    "drag at the viewer's own)")
    ap.add_argument("--drag-seconds", type=float, default=8.0)
    ap.add_argument("--skip", default="", help="comma-separated parts to skip: steady, blocks, drag")
    ap.add_argument("--gpu", action="store_true", help="Chromium on the GPU (hardware ANGLE), not SwiftShader; "
                    "refuses to measure where Chromium falls back to SwiftShader")
    ap.add_argument("--probe", action="store_true", help="print the WebGL renderer Chromium gives a page and exit "
                    "(status 1 with --gpu where it is SwiftShader)")
    ap.add_argument("--output", type=Path, default=None, help="JSON to write")
    ap.add_argument("--policy-weights", default="auto", choices=["auto", "uniform", "texture"])
    ap.add_argument("--with-baked", action="store_true", help="with --run: the baked bundle too, in the same rounds")
    ap.add_argument("--bake-resolution", type=int, default=None, help="--with-baked: its resolution (the default's)")
    args = ap.parse_args(argv)
    skip = set(filter(None, args.skip.split(",")))
    if args.probe:
        renderer = probe_renderer(args.gpu)
        print(renderer)
        return 1 if args.gpu and is_software(renderer) else 0
    if not (args.run or args.bundle):
        ap.error("one of --run or --bundle is needed")

    if args.with_baked and not args.run:
        ap.error("--with-baked needs --run")

    tmp, baked = None, None
    if args.run:
        tmp = tempfile.TemporaryDirectory()
        bundle = Path(tmp.name) / "bundle"
        export_run(args.run, bundle)
        if args.with_baked:
            baked = Path(tmp.name) / "baked"
            bake = BakeConfig() if args.bake_resolution is None else BakeConfig(resolution=args.bake_resolution)
            export_baked_run(args.run, baked, bake)
    else:
        bundle = args.bundle
    m = read_manifest(bundle)
    neural = m.get("kind", "neural") != "baked"
    c2w, fov, n = m["camera"]["c2w"], m["camera"]["fov_x"], args.size
    samplers = [s for s in args.samplers.split(",") if s in m["sampler"]["modes"]] if neural else ["baked"]
    variants = [tuple(int(x) for x in v.split(":")) for v in args.blocks.split(",") if v]
    ref = Reference(bundle, m, n)
    report = {
        "command": " ".join([Path(sys.argv[0]).as_posix()] + list(argv if argv is not None else sys.argv[1:])),
        "bundle": {"source": m["source"], "kind": m.get("kind", "neural"), "bytes": bundle_bytes(bundle),
                   **({"log2_hashmap_size": m["field"]["grid"]["log2_hashmap_size"]} if neural else
                      {"dims": m["field"]["dims"]})},
        "size": [n, n], "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "browser": chromium_version(chromium_path()), "gpu_flag": args.gpu,
        "field_cost": field_cost(m) if neural else None,
        "policy_cost": policy_cost(m) if m["sampler"].get("ppo") else None,
    }
    with BundleServer(bundle, port=0) as srv, open_browser(gpu=args.gpu) as browser, \
            (BundleServer(baked, port=0) if baked else contextlib.nullcontext()) as baked_srv:
        page = open_viewer(browser, srv.url + "index.html" + camera_hash(c2w, n, n, fov, samplers[0], policy=args.policy_weights))
        baked_page = None
        try:
            page.wait_ready(7200)
            targets = [(page, m, ref, s) for s in samplers]
            if baked:
                mb = read_manifest(baked)
                baked_page = open_viewer(browser, baked_srv.url + "index.html" + camera_hash(c2w, n, n, fov, "baked"))
                baked_page.wait_ready(7200)
                sb = baked_page.page.evaluate(STATE)
                report["baked_bundle"] = {"bytes": bundle_bytes(baked), "dims": mb["field"]["dims"],
                                          "resolution": mb["field"]["resolution"],
                                          "exact_first_frame_ms": sb["firstFrameMs"], "exact_ready_ms": sb["readyMs"]}
                targets.append((baked_page, mb, Reference(baked, mb, n), "baked"))
            st = page.page.evaluate(STATE)
            if args.gpu and is_software(st["gpu"]):
                raise SystemExit(f"--gpu: Chromium renders with {st['gpu']}, not a GPU; no numbers written "
                                 "(try PPO_NERF_ANGLE=vulkan)")
            report.update({"webgl_renderer": st["gpu"], "policy_weights": st["policyWeights"], "timer": st["timer"],
                           "exact_first_frame_ms": st["firstFrameMs"], "exact_ready_ms": st["readyMs"]})
            print(f"{st['gpu']}: first frame {st['firstFrameMs']:.0f} ms after navigation", flush=True)
            if "steady" not in skip:
                report["results"] = steady(targets, args)
            if "blocks" not in skip and variants and "ppo" in samplers:
                report["policy_blocks"] = blocks(page, ref, variants, args)
        finally:
            page.page.close()
            if baked_page is not None:
                baked_page.page.close()
        if "drag" not in skip:
            scales = [float(x) for x in args.min_scales.split(",") if x] or [None]
            report["interactive"] = [interactive(browser, srv, n, args, ms) for ms in scales]
            if baked:
                report["baked_interactive"] = [interactive(browser, baked_srv, n, args, ms) for ms in scales]
    print_tables(report)
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.output}")
    if tmp:
        tmp.cleanup()
    return 0


def print_tables(r: dict) -> None:
    n = r["size"][0]
    b = r["bundle"]["bytes"]
    print(f"\n{n}x{n}, {r['webgl_renderer']}, {r['browser']}\n")
    print(f"bundle ({r['bundle']['kind']}): {b['raw'] / 2**20:.2f} MiB raw, {b['gzip'] / 2**20:.2f} MiB gzipped (weights.bin "
          f"{b['files']['weights.bin']['raw'] / 2**20:.2f} / {b['files']['weights.bin']['gzip'] / 2**20:.2f} MiB)")
    print(f"first frame: exact camera {r['exact_first_frame_ms']:.0f} ms (ready {r['exact_ready_ms']:.0f} ms)")
    if "results" in r:
        print("\n| sampler | median frame ms | samples/px (browser / PyTorch) | PSNR vs PyTorch | fetches/px | MACs/px |")
        print("|---|---|---|---|---|---|")
        for x in r["results"]:
            print(f"| {x['sampler']} | {x['median_ms']:.1f} | {x['samples_per_pixel']:.2f} / "
                  f"{x['pytorch_samples_per_pixel']:.2f} | {x['psnr_vs_pytorch']:.1f} dB | {x['fetches_per_pixel']:,.0f} | "
                  f"{x['macs_per_pixel']:,.0f} |")
    if "policy_blocks" in r:
        print("\n| policy block | dilation | median frame ms | / per pixel | samples/px | PSNR vs PyTorch (per-pixel policy) |")
        print("|---|---|---|---|---|---|")
        for x in r["policy_blocks"]:
            print(f"| {x['block']}x{x['block']} | {x['dilate']} | {x['median_ms']:.1f} | {x['over_per_pixel']:.2f} | "
                  f"{x['samples_per_pixel']:.2f} | {x['psnr_vs_pytorch']:.1f} dB |")
    if "baked_bundle" in r:
        bb = r["baked_bundle"]
        print(f"baked bundle {bb['dims']}: {bb['bytes']['gzip'] / 2**20:.2f} MiB gzipped, first frame "
              f"{bb['exact_first_frame_ms']:.0f} ms (ready {bb['exact_ready_ms']:.0f} ms)")
    for x in r.get("interactive", []) + r.get("baked_interactive", []):
        print(f"\ndrag, min scale {x['min_scale']}: {x['frames']} frames, median {x['median_ms']} ms ({x['clock']}), "
              f"p90 {x['p90_ms']}, wall {x['median_wall_ms']}, scale {x['median_scale']}, interval {x['median_interval_ms']} ms, within 1.5x budget: "
              f"{x['within_1_5x_budget']}; free view first frame {x['free_view_first_frame_ms']:.0f} ms, "
              f"ready {x['free_view_ready_ms']:.0f} ms")

if __name__ == "__main__":
    raise SystemExit(main())
