"""A gallery of held-out views: ground truth beside each run's render and its error map.

Reads what `ppo-nerf eval` (or `ppo-nerf bench`) already wrote, renders nothing:

    python benchmarks/capture_gallery.py --data DATA \
        --run ngp-occ=OUT/runs/ngp-occ/eval/test_images --run ngp-capture=OUT/runs/ngp-capture/eval/test_images \
        --output docs/figures/buddha_heldout.png

Each row is one held-out view (every image the first run's folder holds): the photo, then for each
run its render and its error map (``NAME_error.png``), labelled with the run's name and PSNR.
"""

from __future__ import annotations

import argparse
from pathlib import Path
from typing import Optional

import numpy as np


def _load(path: Path) -> np.ndarray:
    import imageio.v3 as iio

    return np.asarray(iio.imread(path))[..., :3]


def _psnr(a: np.ndarray, b: np.ndarray) -> float:
    mse = float(np.mean((a.astype(np.float64) / 255 - b.astype(np.float64) / 255) ** 2))
    return -10.0 * np.log10(max(mse, 1e-12))


def gallery(data: Path, runs: list[tuple[str, Path]], output: Path, only: Optional[list[str]] = None) -> Path:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    views = sorted(p.stem for p in runs[0][1].glob("*.png") if not p.stem.endswith(("_error", "_samples")))
    if only:
        views = [v for v in views if v in only]
    cols = 1 + 2 * len(runs)
    fig, axes = plt.subplots(len(views), cols, figsize=(2.6 * cols, 1.7 * len(views) + 0.3), squeeze=False)
    for r, view in enumerate(views):
        truth = _load(data / "images" / f"{view}.png")
        axes[r, 0].imshow(truth)
        axes[r, 0].set_title(f"{view}: photo", fontsize=7)
        for k, (name, folder) in enumerate(runs):
            render = _load(folder / f"{view}.png")
            axes[r, 1 + 2 * k].imshow(render)
            axes[r, 1 + 2 * k].set_title(f"{name}: {_psnr(render, truth):.2f} dB", fontsize=7)
            axes[r, 2 + 2 * k].imshow(_load(folder / f"{view}_error.png"))
            axes[r, 2 + 2 * k].set_title(f"{name}: error", fontsize=7)
    for ax in axes.flat:
        ax.axis("off")
    fig.tight_layout()
    output.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(output, dpi=110)
    return output


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True, help="the dataset folder (its images/ hold the photos)")
    ap.add_argument("--run", action="append", required=True, metavar="NAME=FOLDER",
                    help="a name and the folder of its eval images (repeat)")
    ap.add_argument("--views", default=None, help="comma-separated view names to show (default: every one)")
    ap.add_argument("--output", type=Path, required=True)
    args = ap.parse_args()
    runs = [(s.split("=", 1)[0], Path(s.split("=", 1)[1])) for s in args.run]
    print(gallery(args.data, runs, args.output, args.views.split(",") if args.views else None))


if __name__ == "__main__":
    main()
