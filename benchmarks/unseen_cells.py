"""What keeping the grid cells that no training camera sees empty changes, on one trained field.

    python benchmarks/unseen_cells.py --run buddha=RUN [--run room=RUN2] [--min-views K] --output OUT.json --figure OUT.png

For each run (one trained with an occupancy grid, as it was trained: with or without ``--cull-unseen``),
renders its held-out views and two novel views, each twice: with the grid as trained, and with
its cells that no training camera may see marked empty (samplers/visibility.py, what
``--cull-unseen`` keeps empty during training). The novel views stand where no training camera
does: on the far side of the object from the cameras' mean, and below it, looking at the box's
centre, with the training photos' field of view. ``--min-views K`` empties the cells that fewer than
K training cameras see instead (a cell one photo sees is not triangulated by any other). Writes each view's PSNR (held out), samples per
ray, opacity and how far the two renders differ, and a figure of the novel views.

Run from the folder the runs were trained from (a run's data path is stored as given).
"""

from __future__ import annotations

import argparse
import json
import math
from pathlib import Path

import numpy as np
import torch

from ppo_nerf.bench.machine import machine_info
from ppo_nerf.data.cameras import look_at
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view, single_camera
from ppo_nerf.pipeline import load_run, resolve_device
from ppo_nerf.samplers.visibility import cells_seen


def novel_cameras(data) -> dict:
    """Two cameras no training camera stands near: opposite the cameras' mean direction from the
    box's centre, and below the centre (against the cameras' mean up), at their median distance."""
    c2w = data.cameras.c2w
    centre = data.inner_aabb.mean(0)
    eyes = c2w[:, :3, 3]
    up = c2w[:, :3, 1].mean(0)
    up = up / up.norm()
    dist = float((eyes - centre).norm(dim=-1).median())
    side = (eyes - centre).mean(0)
    side = side - (side @ up) * up
    side = side / side.norm()
    w, h = data.cameras.size(0)
    fov = 2 * math.atan(w / 2 / float(data.cameras.fx[0]))
    places = {"opposite": centre - side * dist, "below": centre - up * 0.8 * dist + side * 0.3 * dist}
    return {name: single_camera(look_at(eye.tolist(), centre.tolist(), up=up.tolist()), w, h, fov)
            for name, eye in places.items()}


def _view(model, cams, space, bg, chunk) -> dict:
    out = render_view(model, cams, 0, space, bg, chunk=chunk)
    return {"rgb": out["rgb"], "spr": float(out["samples_per_ray"].float().mean()),
            "opacity": float(out["opacity"].float().mean())}


def study(name: str, run: Path, device: torch.device, min_views: int = 1) -> tuple[dict, dict]:
    cfg, model, step, _ = load_run(run, device)
    grid = model.grid
    if grid is None:
        raise SystemExit(f"{run}: the run has no occupancy grid")
    train = load_dataset(cfg.data, "train", cfg.downscale)
    test = load_dataset(cfg.data, "test", cfg.downscale)
    seen = cells_seen(model.space, grid.cfg.resolution, train.cameras.to(device)) >= min_views
    trained = grid.binary.clone()
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    chunk = cfg.train.render_chunk
    targets = test.rgb(bg)
    views = [(test.names[i], test.cameras[i], targets[i]) for i in range(len(test))]
    views += [(f"novel_{k}", c, None) for k, c in novel_cameras(train).items()]
    rows, images = [], {}
    for view, cams, target in views:
        pair = {}
        for mode, binary in (("as_trained", trained), ("unseen_empty", trained & seen)):
            grid.binary.copy_(binary)
            pair[mode] = _view(model, cams, model.space, bg, chunk)
        grid.binary.copy_(trained)
        a, b = pair["as_trained"], pair["unseen_empty"]
        row = {"view": view, "samples_per_ray": [a["spr"], b["spr"]], "opacity": [a["opacity"], b["opacity"]],
               "max_abs_difference": float((a["rgb"] - b["rgb"]).abs().max()),
               "pixels_changed_over_1_255": float(((a["rgb"] - b["rgb"]).abs().amax(-1) > 1 / 255).float().mean())}
        if target is not None:
            row["psnr"] = [psnr(a["rgb"], target), psnr(b["rgb"], target)]
        rows.append(row)
        if target is None:
            images[view] = (a["rgb"].numpy(), b["rgb"].numpy())
    report = {"name": name, "run": run.name, "method": cfg.method, "step": step,
              "trained_with_cull_unseen": bool(grid.cfg.cull_unseen), "grid_resolution": grid.cfg.resolution,
              "training_cameras": len(train), "min_views": min_views, "unseen_fraction": float(1 - seen.float().mean()),
              "occupied_fraction": [float(trained.float().mean()), float((trained & seen).float().mean())],
              "views": rows}
    return report, images


def figure(images: dict, path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    keys = [(name, view) for name in images for view in images[name]]
    fig, axes = plt.subplots(len(keys), 2, figsize=(7.2, 2.3 * len(keys)), squeeze=False)
    for r, (name, view) in enumerate(keys):
        for c, (img, label) in enumerate(zip(images[name][view], ("grid as trained", "unseen cells empty"))):
            axes[r, c].imshow(np.clip(img, 0, 1))
            axes[r, c].set_title(f"{name}, {view.removeprefix('novel_')}: {label}", fontsize=8)
            axes[r, c].axis("off")
    fig.tight_layout()
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, dpi=110)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--run", action="append", required=True, metavar="NAME=RUN")
    ap.add_argument("--output", type=Path, required=True)
    ap.add_argument("--figure", type=Path, default=None)
    ap.add_argument("--min-views", type=int, default=1, metavar="K",
                    help="empty the cells fewer than K training cameras see (1: those none sees)")
    ap.add_argument("--device", default="cpu")
    args = ap.parse_args()
    device = resolve_device(args.device)
    reports, images = [], {}
    for item in args.run:
        name, _, run = item.partition("=")
        report, imgs = study(name, Path(run), device, args.min_views)
        reports.append(report)
        images[name] = imgs
        for v in report["views"]:
            print(name, v["view"], {k: v[k] for k in v if k != "view"})
    out = {"command": "python benchmarks/unseen_cells.py " + " ".join(f"--run {r}" for r in args.run)
           + f" --min-views {args.min_views}",
           "machine": machine_info(),
           "runs": reports}
    args.output.parent.mkdir(parents=True, exist_ok=True)
    args.output.write_text(json.dumps(out, indent=1))
    if args.figure:
        figure(images, args.figure)


if __name__ == "__main__":
    main()
