"""`ppo-nerf eval`: render a split, measure PSNR / SSIM / LPIPS, samples per ray, time and memory.

Writes the eval JSON (its keys are a contract, docs/architecture.md "Contracts") plus, beside it,
each rendered image, its error map and its samples-per-pixel map.
"""

from __future__ import annotations

import statistics
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import to_uint8, write_png
from ppo_nerf.eval.heat_maps import ERROR_VMAX, SAMPLES_VMAX, heat_map
from ppo_nerf.eval.memory import peak_memory_mb, reset_peak
from ppo_nerf.eval.metrics import LPIPS, psnr, ssim
from ppo_nerf.eval.render import render_view, timed_render_view
from ppo_nerf.files import write_json
from ppo_nerf.pipeline import load_run, resolve_device
from ppo_nerf.sizes import AUTO, Size


def _std(values: list) -> Optional[float]:
    vals = [v for v in values if v is not None]
    return statistics.pstdev(vals) if len(vals) > 1 else (0.0 if vals else None)


def _mean(values: list) -> Optional[float]:
    vals = [v for v in values if v is not None]
    return float(np.mean(vals)) if vals else None


def evaluate(run_dir: Path, output: Path, data: Optional[str] = None, split: str = "test", device: str = "auto",
             max_views: Optional[int] = None, save_images: bool = True, lpips_net: str = "alex",
             quiet: bool = False, render_chunk: Size = AUTO) -> dict:
    """Evaluates the run's latest checkpoint on ``split`` and writes the eval JSON to ``output``; returns it.
    ``render_chunk``: rays per chunk (a number), else the run's own, "auto" being the device's."""
    dev = resolve_device(device)
    cfg, model, step, ckpt = load_run(Path(run_dir), dev, render_chunk=render_chunk)
    data_dir = data or cfg.data
    dataset = load_dataset(data_dir, split, cfg.downscale)
    n_views = len(dataset) if max_views is None else min(max_views, len(dataset))
    background = torch.tensor(cfg.background, dtype=torch.float32)
    targets = dataset.rgb(background)
    lpips = LPIPS(lpips_net, dev)
    output = Path(output)
    output.parent.mkdir(parents=True, exist_ok=True)
    image_dir = output.parent / f"{output.stem}_images"
    if save_images:
        image_dir.mkdir(parents=True, exist_ok=True)

    reset_peak(dev)
    per_image, seconds = [], []
    space = model.space
    # One warm-up render so the first timing does not include one-off allocation and kernel selection.
    render_view(model, dataset.cameras, 0, space, background, chunk=cfg.train.render_chunk)
    for i in range(n_views):
        out, secs = timed_render_view(model, dataset.cameras, i, space, background, cfg.train.render_chunk, dev)
        seconds.append(secs)
        pred, gt = out["rgb"], targets[i]
        w, h = dataset.cameras.size(i)  # views may differ in size (a phone held two ways)
        rec = {"name": dataset.names[i], "psnr": psnr(pred, gt), "ssim": ssim(pred, gt),
               "samples_per_ray": float(out["samples_per_ray"].float().mean()), "render_seconds": seconds[-1],
               "width": w, "height": h}
        if lpips.available:
            rec["lpips"] = lpips(pred, gt)
        per_image.append(rec)
        if save_images:
            name = dataset.names[i]
            write_png(image_dir / f"{name}.png", to_uint8(pred))
            err = (pred - gt).abs().mean(-1).numpy()
            write_png(image_dir / f"{name}_error.png", heat_map(err, vmax=ERROR_VMAX))
            write_png(image_dir / f"{name}_samples.png",
                      heat_map(out["samples_per_ray"].float().numpy(), vmax=SAMPLES_VMAX))
        if not quiet:
            print(f"  {dataset.names[i]}: PSNR {rec['psnr']:.2f} dB, SSIM {rec['ssim']:.4f}, "
                  f"{rec['samples_per_ray']:.1f} samples/ray, {seconds[-1]:.3f} s")

    results = {
        "psnr": _mean([r["psnr"] for r in per_image]), "psnr_std": _std([r["psnr"] for r in per_image]),
        "ssim": _mean([r["ssim"] for r in per_image]), "ssim_std": _std([r["ssim"] for r in per_image]),
        "lpips": _mean([r.get("lpips") for r in per_image]) if lpips.available else None,
        "lpips_std": _std([r.get("lpips") for r in per_image]) if lpips.available else None,
        "lpips_net": lpips_net, "lpips_unavailable_reason": lpips.reason,
        "samples_per_ray": _mean([r["samples_per_ray"] for r in per_image]),
        "render_seconds_per_image": float(np.median(seconds)),
        "render_seconds_mean": float(np.mean(seconds)),
        "peak_memory_mb": peak_memory_mb(dev),
        "n_views": n_views, "n_views_in_split": len(dataset),
        "width": dataset.cameras.width, "height": dataset.cameras.height,  # the first view's; per_image has each
    }
    report = {"method": cfg.method, "checkpoint": str(ckpt), "step": step, "data": str(data_dir), "split": split,
              "device": str(dev), "background": list(cfg.background), "results": results, "per_image": per_image}
    write_json(output, report)
    if not quiet:
        print(f"{cfg.method}: PSNR {results['psnr']:.2f} dB, SSIM {results['ssim']:.4f}, "
              f"LPIPS {results['lpips'] if results['lpips'] is not None else 'n/a'}, "
              f"{results['samples_per_ray']:.1f} samples/ray, {results['render_seconds_per_image']:.3f} s/image "
              f"over {n_views} views -> {output}")
    return report
