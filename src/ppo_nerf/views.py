"""Render whole camera views in chunks of rays."""

from __future__ import annotations

import torch

from ppo_nerf.data.cameras import Cameras, camera_rays
from ppo_nerf.models import Model
from ppo_nerf.rays import make_ray_bundle


@torch.no_grad()
def render_view(model: Model, cameras: Cameras, index: int, aabb: torch.Tensor, background: torch.Tensor,
                chunk: int = 4096) -> dict[str, torch.Tensor]:
    """One camera's image: rgb (H, W, 3), depth (H, W), opacity (H, W), samples_per_ray (H, W), all on CPU."""
    device = next(model.parameters()).device
    origins, directions = camera_rays(cameras, index)
    origins, directions = origins.to(device), directions.to(device)
    bg = background.to(device)
    parts: dict[str, list] = {"rgb": [], "depth": [], "opacity": [], "samples_per_ray": []}
    for i in range(0, origins.shape[0], chunk):
        rays = make_ray_bundle(origins[i:i + chunk], directions[i:i + chunk], aabb.to(device))
        out = model.render_rays(rays, bg)
        for k in parts:
            parts[k].append(out[k].float().cpu())
    h, w = cameras.height, cameras.width
    return {"rgb": torch.cat(parts["rgb"]).view(h, w, 3).clamp(0, 1), "depth": torch.cat(parts["depth"]).view(h, w),
            "opacity": torch.cat(parts["opacity"]).view(h, w),
            "samples_per_ray": torch.cat(parts["samples_per_ray"]).view(h, w)}
