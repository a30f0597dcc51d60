"""Side by side on two test views (lego's 2 and 8 by default): photo, the field (PyTorch), the baked bundle (its
PyTorch reference), and both error maps (|error| x 5), written to --output (docs/figures/baked_vs_field_*.png in
docs/benchmarks.md). Paths as in docs/benchmarks.md.

    python benchmarks/baked_side_by_side.py --run RUN --bundle BAKED_BUNDLE [--views 2 8] --output PNG
"""

import argparse
from pathlib import Path

import imageio.v2 as imageio
import numpy as np
import torch
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.eval.render import render_view
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.baked_bundle import load_baked
from ppo_nerf.web.baked_render import render_baked


def _error_map(x: torch.Tensor, gt: torch.Tensor) -> torch.Tensor:
    """|x - gt| averaged over colour, times 5, as grey (H, W, 3)."""
    return (x - gt).abs().mean(-1, keepdim=True).mul(5).clamp(0, 1).expand_as(x)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True)
    ap.add_argument("--bundle", type=Path, required=True, help="the run's baked bundle (export --format baked)")
    ap.add_argument("--views", type=int, nargs="+", default=[2, 8], help="test view indices")
    ap.add_argument("--output", type=Path, default=Path("docs/figures/baked_vs_field_lego_256.png"))
    args = ap.parse_args()
    cfg, model, _, _ = load_run(args.run, torch.device("cpu"))
    data = load_dataset(cfg.data, "test", cfg.downscale)
    bg = torch.tensor(cfg.background, dtype=torch.float32)
    gts = data.rgb(bg)
    m, scene = load_baked(args.bundle)
    rows = []
    for i in args.views:
        f = render_view(model, data.cameras, i, model.space, bg)["rgb"]
        b = render_baked(scene, data.cameras, i)["rgb"]
        g = gts[i]
        rows.append(torch.cat([g, f, b, _error_map(f, g), _error_map(b, g)], 1))
    img = (torch.cat(rows, 0).clamp(0, 1).numpy() * 255).astype(np.uint8)
    img = np.kron(img, np.ones((2, 2, 1), dtype=np.uint8))
    imageio.imwrite(args.output, img)


if __name__ == "__main__":
    main()
