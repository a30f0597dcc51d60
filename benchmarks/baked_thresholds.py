"""What a baked bundle's two thresholds buy: voxels whose opacity code is below a minimum baked empty (they stop
the distance field's jumps; a field of fog has many), and the transmittance at which a ray stops. Both are
applied to one baked bundle, as the bake and the viewer would apply them, so the bundle is baked once.

    python benchmarks/baked_thresholds.py --run RUN --bundle BAKED [--min-codes 1 4 8 16]
        [--terminations 1e-4 1e-3 1e-2] [--max-views 3] --output JSON

For each pair: PSNR against the photos and against PyTorch's render of the field, voxel samples (texel
fetches) and occupied samples per pixel (the reference march, ``web/baked_render.py``).
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
from pathlib import Path

import torch

from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.bake import chebyshev_distance
from ppo_nerf.web.baked_bundle import load_baked
from ppo_nerf.web.baked_render import render_baked


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, type=Path)
    p.add_argument("--bundle", required=True, type=Path, help="a baked bundle of RUN (min code 1)")
    p.add_argument("--min-codes", type=int, nargs="+", default=[1, 4, 8, 16])
    p.add_argument("--terminations", type=float, nargs="+", default=[1e-4, 1e-3, 1e-2])
    p.add_argument("--max-views", type=int, default=3)
    p.add_argument("--output", required=True, type=Path)
    a = p.parse_args()
    m, scene = load_baked(a.bundle)
    cfg, model, step, _ = load_run(a.run, torch.device("cpu"))
    data = load_dataset(cfg.data, "test", cfg.downscale)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    gts = data.rgb(bg)
    views = list(range(min(a.max_views, len(data))))
    fields = {i: render_view(model, data.cameras, i, model.space, bg)["rgb"] for i in views}
    field_vs_gt = sum(psnr(fields[i], gts[i]) for i in views) / len(views)
    dims = m["field"]["dims"]
    baked = scene.voxels.clone()
    rows = []
    for code in a.min_codes:
        v = baked.clone()
        occupied = v[:, 3] >= code
        v[~occupied, 3] = 0
        v[~occupied, 0] = chebyshev_distance(occupied.view(*dims)).view(-1).long()[~occupied]
        scene.voxels = v
        for et in a.terminations:
            scene.early_termination = et
            outs = [render_baked(scene, data.cameras, i) for i in views]
            row = {"min_code": code, "early_termination": et, "occupied_fraction": float(occupied.float().mean()),
                   "baked_vs_gt": sum(psnr(o["rgb"], gts[i]) for o, i in zip(outs, views)) / len(views),
                   "baked_vs_field": sum(psnr(o["rgb"], fields[i]) for o, i in zip(outs, views)) / len(views),
                   "samples_per_pixel": sum(float(o["samples_per_ray"].mean()) for o in outs) / len(views),
                   "hits_per_pixel": sum(float(o["hits_per_ray"].mean()) for o in outs) / len(views)}
            rows.append(row)
            print(json.dumps(row), flush=True)
    out = {"command": "python benchmarks/baked_thresholds.py " + " ".join(sys.argv[1:]),
           "machine": platform.processor() or platform.machine(), "step": step, "views": [data.names[i] for i in views],
           "field_vs_gt": field_vs_gt, "colour": m["field"]["colour"], "resolution": m["field"]["resolution"],
           "rows": rows}
    a.output.write_text(json.dumps(out, indent=1) + "\n")


if __name__ == "__main__":
    main()
