"""The training loop: random rays from all training images -> sampler -> field -> renderer -> MSE.

Read top to bottom: setup, then one step (rays, render, loss, Adam, sampler hook, batch resize),
then logging, validation and checkpoints.
"""

from __future__ import annotations

import json
import math
import time
from pathlib import Path
from typing import Callable, Optional

import torch
from tqdm.auto import tqdm

from ppo_nerf.configs import RunConfig
from ppo_nerf.data.cameras import generate_rays
from ppo_nerf.data.dataset import SceneDataset, load_dataset
from ppo_nerf.encodings.hash_grid_fast import make_optimizer
from ppo_nerf.fields.ngp import max_resolution_from_scene
from ppo_nerf.models import Model
from ppo_nerf.pipeline import build_model, resolve_device, save_checkpoint, save_config
from ppo_nerf.rays import make_ray_bundle
from ppo_nerf.scene_info import scene_info, write_scene_info


def psnr_from_mse(mse: float) -> float:
    return -10.0 * math.log10(max(mse, 1e-12))


class PixelSampler:
    """Random pixels of all training images, as rays plus their RGBA."""

    def __init__(self, data: SceneDataset, device: torch.device):
        self.cameras = data.cameras.to(device)
        n, h, w, _ = data.images.shape
        self.h, self.w = h, w
        self.rgba = data.images.reshape(-1, 4).to(device)  # (N*H*W, 4)
        self.device = device

    def __call__(self, n_rays: int, aabb: torch.Tensor, generator: Optional[torch.Generator] = None):
        idx = torch.randint(0, self.rgba.shape[0], (n_rays,), device=self.device, generator=generator)
        img = idx // (self.h * self.w)
        pix = idx % (self.h * self.w)
        o, d = generate_rays(self.cameras, img, pix % self.w, pix // self.w)
        return make_ray_bundle(o, d, aabb), self.rgba[idx]


def composite(rgba: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    return rgba[:, :3] * rgba[:, 3:] + background * (1.0 - rgba[:, 3:])


class Validator:
    """PSNR on a fixed random subset of validation pixels: cheap enough to run every few seconds
    even for the original NeRF, and the same pixels every time so the curve is comparable."""

    def __init__(self, data: SceneDataset, device: torch.device, background: torch.Tensor, n_pixels: int = 4096,
                 chunk: int = 4096):
        g = torch.Generator().manual_seed(1234)
        sampler = PixelSampler(data, torch.device("cpu"))
        rays, rgba = sampler(min(n_pixels, sampler.rgba.shape[0]), data.aabb, generator=g)
        self.rays = rays.__class__(*(t.to(device) for t in (rays.origins, rays.directions, rays.near, rays.far)))
        self.target = composite(rgba, background).to(device)
        self.background = background.to(device)
        self.chunk = chunk

    @torch.no_grad()
    def __call__(self, model: Model) -> dict[str, float]:
        was_training = model.training
        model.eval()
        rgb, spr = [], []
        for i in range(0, len(self.rays), self.chunk):
            out = model.render_rays(self.rays[i:i + self.chunk], self.background)
            rgb.append(out["rgb"])
            spr.append(out["samples_per_ray"].float())
        model.train(was_training)
        mse = float(torch.mean((torch.cat(rgb) - self.target) ** 2))
        return {"psnr": psnr_from_mse(mse), "samples_per_ray": float(torch.cat(spr).mean())}


def set_scene_resolution(cfg: RunConfig, data: SceneDataset) -> None:
    if cfg.model.field_type == "ngp" and cfg.model.auto_max_resolution:
        info = scene_info(data)
        cfg.model.ngp.grid.max_resolution = max_resolution_from_scene(data.aabb, info["focal"], info["camera_distance"])


def train(cfg: RunConfig, run_dir: Path, quiet: bool = False,
          on_step: Optional[Callable[[int, Model], None]] = None) -> dict:
    """Train a model as `cfg` says and save it in `run_dir`. Returns a summary dict."""
    run_dir = Path(run_dir)
    device = resolve_device(cfg.device)
    torch.manual_seed(cfg.seed)
    tc = cfg.train

    train_data = load_dataset(cfg.data, "train", cfg.downscale)
    val_data = load_dataset(cfg.data, "val", cfg.downscale)
    set_scene_resolution(cfg, train_data)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(run_dir, cfg)
    write_scene_info(run_dir, train_data)

    aabb = train_data.aabb.to(device)
    model = build_model(cfg, train_data.aabb).to(device).train()
    optimizer = make_optimizer(model.param_groups(tc.lr, tc.adam_eps, tc.weight_decay_mlp), lr=tc.lr,
                               betas=tuple(tc.adam_betas))
    base_lrs = [g["lr"] for g in optimizer.param_groups]
    pixels = PixelSampler(train_data, device)
    eval_bg = torch.tensor(cfg.background, dtype=torch.float32, device=device)
    validator = Validator(val_data, device, eval_bg.cpu(), chunk=tc.render_chunk)

    from torch.utils.tensorboard import SummaryWriter  # imported late: it is slow to import
    writer = SummaryWriter(str(run_dir))
    log_file = open(run_dir / "train_log.jsonl", "a")

    def log(record: dict) -> None:
        log_file.write(json.dumps(record) + "\n")
        log_file.flush()

    n_rays = tc.initial_rays
    step = 0
    rays_seen = 0
    t0 = time.perf_counter()
    last_val = -math.inf
    val = {}
    # The bar counts seconds under a time budget, steps otherwise.
    by_time = tc.max_time is not None
    bar = tqdm(total=round(tc.max_time) if by_time else tc.max_steps, unit="s" if by_time else "step",
               disable=quiet, dynamic_ncols=True, desc=cfg.method, mininterval=1.0)
    window = {"loss": 0.0, "samples": 0, "rays": 0, "n": 0, "t": time.perf_counter()}
    try:
        while step < tc.max_steps:
            elapsed = time.perf_counter() - t0
            if tc.max_time is not None and elapsed >= tc.max_time:
                break
            step += 1
            # Exponential decay over whichever budget (steps or time) runs out first, after a short warm-up.
            progress = step / tc.max_steps
            if tc.max_time:
                progress = max(progress, elapsed / tc.max_time)
            scale = tc.lr_final_factor ** min(progress, 1.0) * min(1.0, 0.1 + 0.9 * step / 100)
            for g, lr0 in zip(optimizer.param_groups, base_lrs):
                g["lr"] = lr0 * scale

            rays, rgba = pixels(n_rays, aabb)
            bg = torch.rand(n_rays, 3, device=device) if tc.random_background else eval_bg.expand(n_rays, 3)
            target = composite(rgba, bg)
            out = model.render_rays(rays, bg)
            loss = model.training_loss(out, target)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            hook_stats = model.update(step, rays=rays, out=out, target=target, background=bg, progress=min(progress, 1.0))

            n_samples = int(out["samples_per_ray"].sum())
            rays_seen += n_rays
            window["loss"] += float(loss.detach())
            window["samples"] += n_samples
            window["rays"] += n_rays
            window["n"] += 1
            # Keep the samples per step near the target: this is what bounds time and memory per step.
            ratio = tc.target_samples_per_step / max(n_samples, 1)
            n_rays = int(min(max(n_rays * min(max(ratio, 0.5), 2.0), tc.min_rays), tc.max_rays))

            if step % tc.log_every == 0 or step == 1:
                now = time.perf_counter()
                mse = window["loss"] / window["n"]
                rec = {"step": step, "time": now - t0, "loss": mse, "psnr": psnr_from_mse(mse),
                       "samples_per_ray": window["samples"] / max(window["rays"], 1),
                       "rays_per_s": window["rays"] / max(now - window["t"], 1e-9), "lr": optimizer.param_groups[0]["lr"],
                       "n_rays": n_rays, **hook_stats}
                for k, v in rec.items():
                    if k not in ("step",):
                        writer.add_scalar(k if "/" in k else f"train/{k}", v, step)
                log(rec)
                bar.set_postfix(step=step, psnr=f"{rec['psnr']:.2f}", spr=f"{rec['samples_per_ray']:.1f}",
                                rays_s=f"{rec['rays_per_s']:.0f}", val=f"{val.get('psnr', float('nan')):.2f}")
                window = {"loss": 0.0, "samples": 0, "rays": 0, "n": 0, "t": now}
            if time.perf_counter() - last_val >= tc.val_every_seconds:
                val = validator(model)
                last_val = time.perf_counter()
                writer.add_scalar("val/psnr", val["psnr"], step)
                writer.add_scalar("val/samples_per_ray", val["samples_per_ray"], step)
                log({"step": step, "time": last_val - t0, "val_psnr": val["psnr"],
                     "val_samples_per_ray": val["samples_per_ray"]})
            if step % tc.checkpoint_every == 0:
                save_checkpoint(run_dir, model, step, train_data.aabb, keep=tc.keep_checkpoints)
            if on_step is not None:
                on_step(step, model)
            bar.update(min(round(time.perf_counter() - t0), bar.total) - bar.n if by_time else 1)
    except KeyboardInterrupt:
        if not quiet:
            print("interrupted: saving the last step")
    finally:
        bar.close()
        train_time = time.perf_counter() - t0
        if step > 0:
            path = save_checkpoint(run_dir, model, step, train_data.aabb, keep=tc.keep_checkpoints)
        val = validator(model) if step > 0 else {}
        summary = {"steps": step, "train_seconds": train_time, "rays_per_second": rays_seen / max(train_time, 1e-9),
                   "final_val_psnr": val.get("psnr"), "final_val_samples_per_ray": val.get("samples_per_ray"),
                   "device": str(device)}
        log({"summary": summary})
        (run_dir / "train_summary.json").write_text(json.dumps(summary, indent=2) + "\n")
        writer.close()
        log_file.close()
    if not quiet:
        print(f"trained {step} steps in {train_time:.1f} s; val PSNR {summary['final_val_psnr']:.2f} dB at "
              f"{summary['final_val_samples_per_ray']:.1f} samples/ray; saved {path}")
    return summary
