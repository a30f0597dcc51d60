"""Training rays: random pixels of all training images at once, as rays plus their RGBA.

The pixels of every image sit end to end in one flat (P, 4) tensor, image after image, row-major
within each; images may differ in size (a phone held two ways). A drawn flat index finds its image
by a binary search in the images' start offsets, then its column and row from that image's width:
no per-pixel index tensors, so the memory is the pixels' own.
"""

from __future__ import annotations

from typing import Optional

import torch

from ppo_nerf.data.cameras import generate_rays
from ppo_nerf.data.dataset import SceneDataset
from ppo_nerf.rays import RayBundle
from ppo_nerf.space import SceneSpace


def flat_pixels(images) -> torch.Tensor:
    """(N, H, W, 4) images, or a list of (H_i, W_i, 4), as one (P, 4) tensor, image after image."""
    if isinstance(images, list):
        return torch.cat([img.reshape(-1, 4) for img in images])
    return images.reshape(-1, 4)


def locate(idx: torch.Tensor, starts: torch.Tensor, widths: torch.Tensor
           ) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Flat pixel indices -> (image, column, row); ``starts`` (N,) is each image's first flat index."""
    img = torch.searchsorted(starts, idx, right=True) - 1
    pix = idx - starts[img]
    w = widths[img]
    return img, pix % w, torch.div(pix, w, rounding_mode="floor")


class PixelSampler:
    """Draws pixels uniformly over every image of a split, so each batch mixes many cameras."""

    def __init__(self, data: SceneDataset, device: torch.device):
        self.cameras = data.cameras.to(device)
        self.rgba = flat_pixels(data.images).to(device)  # (P, 4)
        counts = data.cameras.widths * data.cameras.heights
        self.widths = data.cameras.widths.to(device)
        self.starts = (torch.cumsum(counts, 0) - counts).to(device)
        self.device = device

    def __len__(self) -> int:
        return self.rgba.shape[0]

    def __call__(self, n_rays: int, space: SceneSpace, generator: Optional[torch.Generator] = None
                 ) -> tuple[RayBundle, torch.Tensor]:
        """``n_rays`` rays of the scene ``space`` and their pixels' straight-alpha RGBA (n_rays, 4);
        each ray's ``camera_indices`` is its image's index in the split."""
        idx = torch.randint(0, self.rgba.shape[0], (n_rays,), device=self.device, generator=generator)
        img, px, py = locate(idx, self.starts, self.widths)
        o, d = generate_rays(self.cameras, img, px, py)
        rays = space.ray_bundle(o, d)
        rays.camera_indices = img  # (n_rays,) long
        return rays, self.rgba[idx]
