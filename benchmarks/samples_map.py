"""Figure: one test view's render and samples-per-pixel map for each run, side by side.

    python benchmarks/samples_map.py --runs outputs/bench-lego/ngp-occ outputs/bench-lego/ppo-nerf \
        --view 0 --output docs/samples_per_pixel.png
"""

from __future__ import annotations

import argparse
from pathlib import Path

import torch


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--runs", nargs="+", required=True)
    p.add_argument("--view", type=int, default=0, help="index in the test split")
    p.add_argument("--output", required=True)
    p.add_argument("--vmax", type=float, default=32.0, help="samples per pixel at the top of the colour scale")
    args = p.parse_args()

    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from ppo_nerf.data.dataset import load_dataset
    from ppo_nerf.metrics import psnr
    from ppo_nerf.pipeline import load_run
    from ppo_nerf.views import render_view

    runs = [Path(r) for r in args.runs]
    fig, axes = plt.subplots(2, len(runs) + 1, figsize=(3.0 * (len(runs) + 1) + 1.0, 6.6), squeeze=False,
                             layout="constrained")
    image = None
    for col, run in enumerate(runs, start=1):
        cfg, model, _, _ = load_run(run, torch.device("cpu"))
        data = load_dataset(cfg.data, "test", cfg.downscale)
        bg = torch.tensor(cfg.background, dtype=torch.float32)
        gt = data.rgb(bg)[args.view]
        out = render_view(model, data.cameras, args.view, model.field.aabb, bg, chunk=cfg.train.render_chunk)
        spp = out["samples_per_ray"].float()
        axes[0, col].imshow(out["rgb"].numpy())
        axes[0, col].set_title(f"{cfg.method}: {psnr(out['rgb'], gt):.2f} dB")
        image = axes[1, col].imshow(spp.numpy(), cmap="inferno", vmin=0, vmax=args.vmax)
        axes[1, col].set_title(f"{cfg.method}\nmean {spp.mean():.1f} samples/pixel")
        if col == 1:
            axes[0, 0].imshow(gt.numpy())
            axes[0, 0].set_title(f"ground truth ({data.names[args.view]})")
    axes[1, 0].axis("off")
    for ax in axes.flat:
        ax.set_xticks([])
        ax.set_yticks([])
    fig.colorbar(image, ax=axes[1, :].tolist(), shrink=0.8, label="samples per pixel")
    fig.suptitle("Samples per pixel at inference (of 192 candidate intervals)")
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(args.output, dpi=100)
    print(f"wrote {args.output}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
