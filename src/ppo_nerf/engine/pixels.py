"""Training rays: random pixels of all training images at once, as rays plus their RGBA."""

from __future__ import annotations

from typing import Optional

import torch

from ppo_nerf.data.cameras import generate_rays
from ppo_nerf.data.dataset import SceneDataset
from ppo_nerf.rays import RayBundle
from ppo_nerf.space import SceneSpace


class PixelSampler:
    """Draws pixels uniformly over every image of a split, so each batch mixes many cameras."""

    def __init__(self, data: SceneDataset, device: torch.device):
        self.cameras = data.cameras.to(device)
        n, h, w, _ = data.images.shape
        self.h, self.w = h, w
        self.rgba = data.images.reshape(-1, 4).to(device)  # (N*H*W, 4)
        self.device = device

    def __len__(self) -> int:
        return self.rgba.shape[0]

    def __call__(self, n_rays: int, space: SceneSpace, generator: Optional[torch.Generator] = None
                 ) -> tuple[RayBundle, torch.Tensor]:
        """``n_rays`` rays of the scene ``space`` and their pixels' straight-alpha RGBA (n_rays, 4)."""
        idx = torch.randint(0, self.rgba.shape[0], (n_rays,), device=self.device, generator=generator)
        img = idx // (self.h * self.w)
        pix = idx % (self.h * self.w)
        o, d = generate_rays(self.cameras, img, pix % self.w, pix // self.w)
        return space.ray_bundle(o, d), self.rgba[idx]
