"""Where a trained field puts a capture's surfaces, against the points COLMAP triangulated.

For every photo of a split, the rays through its known-depth positions (the sparse depth maps
``process-data`` writes, data/dataset.py reads) are rendered, and the distance at which each ray's
weight passes one half (its median depth) is compared with the point's:

    python benchmarks/capture_depth_check.py --run RUN [--split train] [--out FILE.json]

Per photo: the median relative error |median depth - D| / D, the share of rays within 5 %, and the
share whose weight has passed one half more than 5 % in front of the point (floaters). A field that
learnt the geometry has small errors on the training photos too; one that painted each photo on
floaters of its own has large ones, mostly in front.
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import torch


def median_depth(out: dict) -> torch.Tensor:
    """(R,) the distance where each ray's accumulated weight reaches one half (nan where it never does)."""
    from ppo_nerf.rendering import exclusive_segment_cumsum

    samples, w = out["ray_samples"], out["weights"]
    passed = (exclusive_segment_cumsum(w, samples.ray_indices, samples.n_rays) + w) >= 0.5  # (S,)
    t = 0.5 * (samples.t_starts + samples.t_ends)
    first = torch.full((samples.n_rays,), float("inf"))
    first = first.scatter_reduce(0, samples.ray_indices[passed], t[passed], reduce="amin")
    return torch.where(torch.isinf(first), torch.full_like(first, float("nan")), first)


@torch.no_grad()
def check(run: Path, split: str) -> dict:
    from ppo_nerf.data.cameras import generate_rays
    from ppo_nerf.data.dataset import load_dataset
    from ppo_nerf.pipeline import load_run

    cfg, model, step, _ = load_run(run, torch.device("cpu"))
    data = load_dataset(cfg.data, split, cfg.downscale, depth=True)
    if data.depths is None:
        raise SystemExit(f"{cfg.data}: no depth maps (process-data writes them)")
    background = torch.tensor(cfg.background, dtype=torch.float32)
    photos = []
    for i, (name, pts) in enumerate(zip(data.names, data.depths)):
        x, y, known = pts.unbind(1)
        o, d = generate_rays(data.cameras, torch.full((len(pts),), i), x - 0.5, y - 0.5)
        got = torch.cat([median_depth(model.render_rays(model.space.ray_bundle(o[j:j + 4096], d[j:j + 4096]),
                                                         background)) for j in range(0, len(pts), 4096)])
        rel = (got - known) / known
        photos.append({"name": name, "points": len(pts),
                       "median_relative_error": float(rel.abs().nanmedian()),
                       "within_5_percent": float((rel.abs() < 0.05).float().mean()),
                       "in_front_by_5_percent": float((rel < -0.05).float().mean())})
    return {"run": run.name, "method": cfg.method, "step": step, "split": split, "photos": photos}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--split", default="train")
    ap.add_argument("--out", type=Path, default=None)
    args = ap.parse_args()
    report = check(args.run, args.split)
    for p in report["photos"]:
        print(f"{p['name']}: {p['points']} points, median |error| {100 * p['median_relative_error']:.1f} %, "
              f"within 5 % {100 * p['within_5_percent']:.0f} %, in front {100 * p['in_front_by_5_percent']:.0f} %")
    if args.out:
        args.out.write_text(json.dumps(report, indent=1))


if __name__ == "__main__":
    main()
