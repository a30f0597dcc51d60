"""The baked bundle against the trained field on a run's test views: PSNR of the baked reference render
against PyTorch's render of the field (and both against the photos), samples (texel fetches) per pixel,
counted cost per pixel and the bundle's size, per bake resolution.

    python benchmarks/baked_quality.py --run RUN [--resolutions 128 192] [--supersample 1 2] [--colour sh1-grey diffuse]
        [--max-views 10] --output JSON
"""

from __future__ import annotations

import argparse
import gzip
import json
import platform
import shutil
import sys
import time
from pathlib import Path

import torch

from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.bake import COLOURS, BakeConfig
from ppo_nerf.web.baked_bundle import export_baked_run, load_baked
from ppo_nerf.web.baked_render import render_baked

sys.path.insert(0, str(Path(__file__).resolve().parent))
from shader_cost import baked_cost  # noqa: E402


def measure(run: Path, out_dir: Path, resolution: int, max_views: int, supersample: int, colour: str) -> dict:
    t = time.perf_counter()
    bundle = out_dir / f"baked_{resolution}_ss{supersample}_{colour}"
    if bundle.exists():
        shutil.rmtree(bundle)
    export_baked_run(run, bundle, BakeConfig(resolution=resolution, supersample=supersample, colour=colour))
    bake_s = time.perf_counter() - t
    m, scene = load_baked(bundle)
    cfg, model, _, _ = load_run(run, torch.device("cpu"))
    data = load_dataset(cfg.data, "test", cfg.downscale)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    gts = data.rgb(bg)
    views = []
    for i in range(min(max_views, len(data))):
        field = render_view(model, data.cameras, i, model.space, bg)
        baked = render_baked(scene, data.cameras, i)
        views.append({"name": data.names[i], "baked_vs_field": psnr(baked["rgb"], field["rgb"]),
                      "field_vs_gt": psnr(field["rgb"], gts[i]), "baked_vs_gt": psnr(baked["rgb"], gts[i]),
                      "baked_spp": float(baked["samples_per_ray"].mean()),
                      "baked_hits": float(baked["hits_per_ray"].mean()),
                      "baked_iterations": float(baked["iterations_per_ray"].mean()),
                      "baked_checks": float(baked["checks_per_ray"].mean()),
                      "field_spp": float(field["samples_per_ray"].float().mean())})
    mean = lambda k: sum(v[k] for v in views) / len(views)  # noqa: E731
    blob = (bundle / "weights.bin").read_bytes()
    files = [p for p in bundle.iterdir() if p.is_file()]
    return {"resolution": resolution, "supersample": supersample, "colour": colour, "dims": m["field"]["dims"],
            "colour_directions": m["field"]["colour"], "bake_seconds": bake_s, "views": views,
            **{k: mean(k) for k in ("baked_vs_field", "field_vs_gt", "baked_vs_gt", "baked_spp", "baked_hits",
                                    "baked_iterations", "baked_checks", "field_spp")},
            "field_minus_baked_vs_gt_db": mean("field_vs_gt") - mean("baked_vs_gt"),
            "occupied_fraction": m["sampler"]["occupied_fraction"],
            "weights_bytes": len(blob), "weights_gzip_bytes": len(gzip.compress(blob, 6)),
            "bundle_gzip_bytes": sum(len(gzip.compress(p.read_bytes(), 6)) for p in files),
            "cost_per_pixel": baked_cost(m, mean("baked_spp"), mean("baked_hits"), mean("baked_iterations"),
                                         mean("baked_checks"))}


def main() -> None:
    p = argparse.ArgumentParser()
    p.add_argument("--run", required=True)
    p.add_argument("--resolutions", type=int, nargs="+", default=[128])
    p.add_argument("--max-views", type=int, default=10)
    p.add_argument("--supersample", type=int, nargs="+", default=[BakeConfig().supersample])
    p.add_argument("--colour", nargs="+", default=[BakeConfig().colour], choices=COLOURS)
    p.add_argument("--work", default="/tmp/baked_quality")
    p.add_argument("--output", required=True)
    a = p.parse_args()
    rows = [measure(Path(a.run), Path(a.work), r, a.max_views, ss, c)
            for r in a.resolutions for ss in a.supersample for c in a.colour]
    for r in rows:
        print(f"R={r['resolution']} ss={r['supersample']} {r['colour']} dims={r['dims']}: baked vs field {r['baked_vs_field']:.2f} dB; "
              f"vs photos: field {r['field_vs_gt']:.2f}, baked {r['baked_vs_gt']:.2f} dB; {r['baked_spp']:.1f} samples/px, "
              f"{r['cost_per_pixel']['fetches']:.1f} fetches/px (field {r['field_spp']:.1f} samples); "
              f"bundle {r['bundle_gzip_bytes'] / 2**20:.2f} MiB gzipped; bake {r['bake_seconds']:.0f} s")
    Path(a.output).write_text(json.dumps({"command": " ".join(sys.argv), "machine": platform.processor() or platform.machine(),
                                          "run": a.run, "rows": rows}, indent=1) + "\n")


if __name__ == "__main__":
    main()
