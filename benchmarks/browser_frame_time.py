"""Frame time of the WebGL2 viewer in headless Chromium, per sampler, in one browser session.

    python benchmarks/browser_frame_time.py --run RUN [--size 100] [--frames 3] [--rounds 3] [--uniform-frames 2]

Exports RUN to a bundle (or takes --bundle), serves it on loopback, opens the viewer at the bundle's
default camera at SIZE x SIZE and times each sampler with ``ppoNerf.benchmark`` (each frame: all
passes plus a one-pixel read-back that waits for the GPU; one warm-up frame first), in rounds that
alternate the samplers; the median over all of a sampler's frames is reported. Also renders the
same camera with the PyTorch reference of the bundle and reports PSNR and samples per pixel of the two,
and the shader cost per pixel (texture fetches, multiply-adds) with what 800x800 at 60 fps would need.
Writes JSON (--output) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import io
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view, single_camera
from ppo_nerf.web.bundle import load_bundle, read_manifest
from ppo_nerf.web.export import export_run, format_summary
from ppo_nerf.web.headless import camera_hash, open_browser, open_viewer
from ppo_nerf.web.server import BundleServer


def field_cost(m: dict) -> dict:
    """Per field evaluation: hash-table texel fetches and multiply-adds of the two MLPs."""
    t = m["tensors"]
    macs = sum(int(np.prod(t[f"{n}.weight"]["shape"])) for n in m["field"]["density_mlp"] + m["field"]["color_mlp"])
    return {"fetches": 8 * m["field"]["grid"]["n_levels"], "macs": macs}


def policy_cost(m: dict) -> dict:
    """Per pixel: the actor MLP without the origin columns (folded on the CPU), its weight reads (vec4
    loads from uniform blocks, or texel fetches where the GPU's blocks are too small) and the grid fetches."""
    p = m["sampler"]["ppo"]
    n_pos = 3 * (1 + 2 * p["pos_freqs"])
    macs, tiles = 0, 0
    for i, n in enumerate(p["policy"]):
        out, inp = m["tensors"][f"{n}.weight"]["shape"]
        inp -= n_pos if i == 0 else 0
        macs += out * inp
        tiles += math.ceil(out / 4) * math.ceil(inp / 4)
    return {"macs": macs, "weight_reads": 4 * tiles, "fetches": m["sampler"]["n_bins"]}


def pixel_cost(m: dict, mode: str, spp: float) -> dict:
    f = field_cost(m)
    k = m["sampler"]["n_bins"]
    fetches, macs, weight_reads = spp * f["fetches"], spp * f["macs"], 0
    if mode == "occupancy":
        fetches += k
    if mode == "ppo":
        p = policy_cost(m)
        fetches += p["fetches"]
        macs += p["macs"]
        weight_reads = p["weight_reads"]
    return {"fetches": fetches, "macs": macs, "policy_weight_reads": weight_reads}


def chromium_version(path: str) -> str:
    try:
        return subprocess.run([path, "--version"], capture_output=True, text=True, timeout=30).stdout.strip()
    except Exception:  # noqa: BLE001 (a version string is nice to have)
        return "unknown"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    src = ap.add_mutually_exclusive_group(required=True)
    src.add_argument("--run", type=Path)
    src.add_argument("--bundle", type=Path)
    ap.add_argument("--size", type=int, default=100, help="frame width = height in pixels")
    ap.add_argument("--samplers", default="ppo,uniform,occupancy")
    ap.add_argument("--frames", type=int, default=3, help="timed frames per sampler and round")
    ap.add_argument("--rounds", type=int, default=3, help="rounds over the samplers (uniform: first round only)")
    ap.add_argument("--uniform-frames", type=int, default=2, help="timed frames of the (slow) uniform sampler")
    ap.add_argument("--output", type=Path, default=None, help="JSON to write")
    ap.add_argument("--policy-weights", default="auto", choices=["auto", "uniform", "texture"],
                    help="where the viewer keeps the policy's weights")
    args = ap.parse_args(argv)

    tmp = None
    if args.run:
        tmp = tempfile.TemporaryDirectory()
        bundle = Path(tmp.name) / "bundle"
        summary = export_run(args.run, bundle)
        print(format_summary(summary))
    else:
        bundle = args.bundle
    m = read_manifest(bundle)
    c2w, fov, n = m["camera"]["c2w"], m["camera"]["fov_x"], args.size
    samplers = args.samplers.split(",")
    results = []
    from ppo_nerf.web.headless import chromium_path

    with BundleServer(bundle, port=0) as srv, open_browser() as browser:
        page = open_viewer(browser, srv.url + "index.html" + camera_hash(c2w, n, n, fov, samplers[0], policy=args.policy_weights))
        page.wait_ready(600)
        gpu = page.page.evaluate("() => ppoNerf.gpu")
        policy_weights = page.page.evaluate("() => ppoNerf.policyWeights")
        # Rounds alternate the samplers so that a drift of the (shared, noisy) machine hits them alike;
        # the slow uniform sampler runs in the first round only.
        frames_ms: dict[str, list] = {s: [] for s in samplers}
        spp: dict[str, float] = {}
        for rnd in range(args.rounds):
            for s in samplers:
                if s == "uniform" and rnd > 0:
                    continue
                r = page.benchmark(args.uniform_frames if s == "uniform" else args.frames, s, timeout_s=3600)
                frames_ms[s] += r["framesMs"]
                spp[s] = r["samplesPerPixel"]
                print(f"round {rnd + 1}: {s:10s} median {r['medianMs']:9.1f} ms, {r['samplesPerPixel']:.2f} samples/px",
                      flush=True)
        import imageio.v2 as imageio

        for s in samplers:
            page.benchmark(1, s, timeout_s=3600)  # leave this sampler's frame for the snapshot
            img = imageio.imread(io.BytesIO(page.snapshot_png()))[..., :3]
            _, model = load_bundle(bundle, s)
            out = render_view(model, single_camera(torch.tensor(c2w).view(4, 4), n, n, fov), 0, model.field.aabb,
                              torch.tensor(m["scene"]["background"]))
            ref = (out["rgb"].numpy() * 255 + 0.5).astype(np.uint8)
            cost = pixel_cost(m, s, spp[s])
            results.append({
                "sampler": s, "frames": len(frames_ms[s]), "median_ms": statistics.median(frames_ms[s]),
                "frames_ms": frames_ms[s], "samples_per_pixel": spp[s],
                "pytorch_samples_per_pixel": float(out["samples_per_ray"].float().mean()),
                "psnr_vs_pytorch": float(psnr(torch.from_numpy(img / 255.0), torch.from_numpy(ref / 255.0))),
                "fetches_per_pixel": cost["fetches"], "macs_per_pixel": cost["macs"],
                "policy_weight_reads_per_pixel": cost["policy_weight_reads"], "policy_weights": policy_weights,
            })
    by = {r["sampler"]: r for r in results}
    px_rate = 800 * 800 * 60
    for r in results:
        r["at_800x800_60fps"] = {"tmac_per_s": r["macs_per_pixel"] * px_rate / 1e12,
                                 "gfetch_per_s": r["fetches_per_pixel"] * px_rate / 1e9}
    report = {
        "command": " ".join([Path(sys.argv[0]).as_posix()] + list(argv if argv is not None else sys.argv[1:])),
        "bundle": {"source": m["source"], "weights_bytes": m["weights"]["bytes"],
                   "log2_hashmap_size": m["field"]["grid"]["log2_hashmap_size"]},
        "size": [n, n], "machine": {"platform": platform.platform(), "cpus": os.cpu_count()},
        "browser": chromium_version(chromium_path()), "webgl_renderer": gpu, "policy_weights": policy_weights,
        "field_cost": field_cost(m), "policy_cost": policy_cost(m) if "ppo" in m["sampler"] else None,
        "results": results,
    }
    if "uniform" in by and "ppo" in by:
        report["uniform_over_ppo"] = by["uniform"]["median_ms"] / by["ppo"]["median_ms"]
    if "occupancy" in by and "ppo" in by:
        report["occupancy_over_ppo"] = by["occupancy"]["median_ms"] / by["ppo"]["median_ms"]
    print(f"\n{n}x{n}, {gpu}, {report['browser']}\n")
    print("| sampler | median frame ms | samples/px (browser / PyTorch) | PSNR vs PyTorch | fetches/px | MACs/px | "
          "800x800@60: TMAC/s | Gfetch/s |")
    print("|---|---|---|---|---|---|---|---|")
    for r in results:
        a = r["at_800x800_60fps"]
        print(f"| {r['sampler']} | {r['median_ms']:.1f} | {r['samples_per_pixel']:.2f} / {r['pytorch_samples_per_pixel']:.2f} "
              f"| {r['psnr_vs_pytorch']:.1f} dB | {r['fetches_per_pixel']:,.0f} | {r['macs_per_pixel']:,.0f} | "
              f"{a['tmac_per_s']:.2f} | {a['gfetch_per_s']:.1f} |")
    for k in ("uniform_over_ppo", "occupancy_over_ppo"):
        if k in report:
            print(f"{k}: {report[k]:.2f}")
    if args.output:
        args.output.parent.mkdir(parents=True, exist_ok=True)
        args.output.write_text(json.dumps(report, indent=1) + "\n")
        print(f"wrote {args.output}")
    if tmp:
        tmp.cleanup()
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
