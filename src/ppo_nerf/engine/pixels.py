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
        # The positions of known depth (a sparse map's few, or every pixel of a true one): (D, 3) x, y,
        # distance, and each one's image; what depth_rays draws from (None where the data has no depth).
        self.depth, self.depth_image = None, None
        if data.depths is not None:
            self.depth = torch.cat(data.depths).to(device)
            self.depth_image = torch.cat([torch.full((len(d),), i, dtype=torch.long)
                                          for i, d in enumerate(data.depths)]).to(device)

    def __len__(self) -> int:
        return self.rgba.shape[0]

    def __call__(self, n_rays: int, space: SceneSpace, generator: Optional[torch.Generator] = None
                 ) -> tuple[RayBundle, torch.Tensor]:
        """``n_rays`` rays of the scene ``space`` and their pixels' straight-alpha RGBA (n_rays, 4);
        each ray's ``camera_indices`` is its image's index in the split."""
        idx = torch.randint(0, self.rgba.shape[0], (n_rays,), device=self.device, generator=generator)
        return self._rays(idx, space), self.rgba[idx]

    def _rays(self, idx: torch.Tensor, space: SceneSpace) -> RayBundle:
        img, px, py = locate(idx, self.starts, self.widths)
        o, d = generate_rays(self.cameras, img, px, py)
        rays = space.ray_bundle(o, d)
        rays.camera_indices = img  # (n_rays,) long
        return rays

    @property
    def has_depth(self) -> bool:
        """The split has pixels of known depth (its frames name depth maps, and they were read)."""
        return self.depth is not None and len(self.depth) > 0

    def depth_rays(self, n_rays: int, space: SceneSpace) -> tuple[RayBundle, torch.Tensor, torch.Tensor]:
        """``n_rays`` rays through positions of known depth (each through its own point, not its
        pixel's centre), the RGBA of the pixel holding it (n_rays, 4) and the depth (n_rays,)."""
        pick = torch.randint(0, len(self.depth), (n_rays,), device=self.device)
        img, (x, y, depth) = self.depth_image[pick], self.depth[pick].unbind(1)
        o, d = generate_rays(self.cameras, img, x - 0.5, y - 0.5)  # generate_rays adds the half pixel
        rays = space.ray_bundle(o, d)
        rays.camera_indices = img
        idx = self.starts[img] + y.long() * self.widths[img] + x.long()
        return rays, self.rgba[idx], depth
