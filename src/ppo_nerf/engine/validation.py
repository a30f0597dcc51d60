"""Validation during training: PSNR and samples per ray on a fixed set of validation pixels."""

from __future__ import annotations

import torch

from ppo_nerf.data.dataset import SceneDataset
from ppo_nerf.data.images import composite
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.eval.metrics import psnr_from_mse
from ppo_nerf.models import Model
from ppo_nerf.space import SceneSpace


class Validator:
    """PSNR on a fixed random subset of validation pixels: cheap enough to run every few seconds
    even for the original NeRF, and the same pixels every time so the curve is comparable."""

    def __init__(self, data: SceneDataset, space: SceneSpace, device: torch.device, background: torch.Tensor,
                 n_pixels: int = 4096, chunk: int = 4096):
        g = torch.Generator().manual_seed(1234)
        sampler = PixelSampler(data, torch.device("cpu"))
        cpu_space = SceneSpace(space.aabb.cpu(), space.unbounded)
        rays, rgba = sampler(min(n_pixels, len(sampler)), cpu_space, generator=g)
        rays.camera_indices = None  # not training images: a held-out view's mean appearance code
        self.rays = rays.to(device)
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
