"""The training loop: random rays from all training images -> sampler -> field -> renderer -> MSE.

Read top to bottom: setup, then one step (learning rate, rays, render, loss, Adam, sampler hook,
batch resize), then logging, validation and checkpoints.
"""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Callable, Optional

import torch
from tqdm.auto import tqdm

from ppo_nerf.configs import RunConfig
from ppo_nerf.data.dataset import SceneDataset, load_dataset
from ppo_nerf.data.images import composite
from ppo_nerf.engine.optim import budget_progress, lr_scale, make_optimizer, set_lr
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.engine.run_log import RunLog
from ppo_nerf.engine.validation import Validator
from ppo_nerf.eval.metrics import psnr_from_mse
from ppo_nerf.eval.scene_info import scene_info, write_scene_info
from ppo_nerf.fields.ngp import max_resolution_from_scene
from ppo_nerf.files import write_json
from ppo_nerf.models import Model
from ppo_nerf.pipeline import build_model, resolve_device, save_checkpoint, save_config


def set_scene_resolution(cfg: RunConfig, data: SceneDataset) -> None:
    """The hash grid's N_max from the images and the cameras, where the config asks for it."""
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

    # ---- setup: data, model, optimiser, logs
    train_data = load_dataset(cfg.data, "train", cfg.downscale)
    val_data = load_dataset(cfg.data, "val", cfg.downscale)
    set_scene_resolution(cfg, train_data)
    run_dir.mkdir(parents=True, exist_ok=True)
    save_config(run_dir, cfg)
    write_scene_info(run_dir, train_data)

    aabb = train_data.aabb.to(device)
    model = build_model(cfg, train_data.aabb).to(device).train()
    optimizer = make_optimizer(model, tc)
    pixels = PixelSampler(train_data, device)
    eval_bg = torch.tensor(cfg.background, dtype=torch.float32, device=device)
    validator = Validator(val_data, device, eval_bg.cpu(), chunk=tc.render_chunk)
    log = RunLog(run_dir)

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
    window = _Window()
    try:
        while step < tc.max_steps:
            elapsed = time.perf_counter() - t0
            if tc.max_time is not None and elapsed >= tc.max_time:
                break
            step += 1
            # ---- one step
            progress = budget_progress(step, elapsed, tc)
            set_lr(optimizer, lr_scale(step, progress, tc))

            rays, rgba = pixels(n_rays, aabb)
            bg = torch.rand(n_rays, 3, device=device) if tc.random_background else eval_bg.expand(n_rays, 3)
            target = composite(rgba, bg)
            out = model.render_rays(rays, bg)
            loss = model.training_loss(out, target)
            optimizer.zero_grad(set_to_none=True)
            loss.backward()
            optimizer.step()
            hook_stats = model.update(step, rays=rays, out=out, target=target, background=bg, progress=progress)

            n_samples = int(out["samples_per_ray"].sum())
            rays_seen += n_rays
            window.add(float(loss.detach()), n_samples, n_rays)
            # Keep the samples per step near the target: this is what bounds time and memory per step.
            ratio = tc.target_samples_per_step / max(n_samples, 1)
            n_rays = int(min(max(n_rays * min(max(ratio, 0.5), 2.0), tc.min_rays), tc.max_rays))

            # ---- logging, validation, checkpoints
            if step % tc.log_every == 0 or step == 1:
                rec = {"step": step, "time": time.perf_counter() - t0, **window.record(),
                       "lr": optimizer.param_groups[0]["lr"], "n_rays": n_rays, **hook_stats}
                log.scalars(rec, step)
                log.line(rec)
                bar.set_postfix(step=step, psnr=f"{rec['psnr']:.2f}", spr=f"{rec['samples_per_ray']:.1f}",
                                rays_s=f"{rec['rays_per_s']:.0f}", val=f"{val.get('psnr', float('nan')):.2f}")
                window = _Window()
            if time.perf_counter() - last_val >= tc.val_every_seconds:
                val = validator(model)
                last_val = time.perf_counter()
                log.scalars(val, step, prefix="val")
                log.line({"step": step, "time": last_val - t0, "val_psnr": val["psnr"],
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
        log.line({"summary": summary})
        write_json(run_dir / "train_summary.json", summary)
        log.close()
    if not quiet:
        print(f"trained {step} steps in {train_time:.1f} s; val PSNR {summary['final_val_psnr']:.2f} dB at "
              f"{summary['final_val_samples_per_ray']:.1f} samples/ray; saved {path}")
    return summary


class _Window:
    """Loss, samples and rays since the last log line: what the line reports as means and rates."""

    def __init__(self) -> None:
        self.loss, self.samples, self.rays, self.n = 0.0, 0, 0, 0
        self.t = time.perf_counter()

    def add(self, loss: float, samples: int, rays: int) -> None:
        self.loss += loss
        self.samples += samples
        self.rays += rays
        self.n += 1

    def record(self) -> dict[str, float]:
        mse = self.loss / max(self.n, 1)
        return {"loss": mse, "psnr": psnr_from_mse(mse), "samples_per_ray": self.samples / max(self.rays, 1),
                "rays_per_s": self.rays / max(time.perf_counter() - self.t, 1e-9)}
