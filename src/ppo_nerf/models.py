"""Models: a field, a sampler and the volume renderer composed into `render_rays`."""

from __future__ import annotations

import torch
from torch import nn

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import volume_render
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.hierarchical import HierarchicalSampler
from ppo_nerf.space import SceneSpace


class Model(nn.Module):
    """Common interface of every preset's model."""

    field: nn.Module
    sampler: Sampler

    def render_rays(self, rays: RayBundle, background: torch.Tensor) -> dict[str, torch.Tensor]:
        """rgb (R,3), opacity (R,), depth (R,), samples_per_ray (R,) (+ training extras)."""
        raise NotImplementedError

    @property
    def space(self) -> SceneSpace:
        """The scene's box and whether space beyond it is contracted: what makes the model's rays."""
        return self.field.space

    def density_fn(self, x: torch.Tensor) -> torch.Tensor:
        return self.field.density(x)

    def training_loss(self, out: dict, target: torch.Tensor) -> torch.Tensor:
        return torch.mean((out["rgb"] - target) ** 2)

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        raise NotImplementedError

    def update(self, step: int, **kwargs) -> dict[str, float]:
        """After each optimiser step: the sampler's hook (grid refresh, PPO update)."""
        return self.sampler.update(step, density_fn=self.density_fn, field=self.field, **kwargs)


def shade(field: nn.Module, rays: RayBundle, samples: RaySamples, background: torch.Tensor) -> dict:
    if len(samples) == 0:
        # Nothing to evaluate (every ray misses or is culled): the background alone, still differentiable-safe.
        n = len(rays)
        bg = background.expand(n, 3) if background.dim() == 1 else background
        z = rays.origins.new_zeros(n)
        return {"rgb": bg.clone(), "opacity": z, "depth": z, "weights": z[:0],
                "samples_per_ray": torch.zeros(n, dtype=torch.long, device=z.device)}
    x = samples.positions(rays)
    sigma, rgb = field(x, rays.directions, ray_indices=samples.ray_indices)
    return volume_render(samples, sigma, rgb, background)


class NGPModel(Model):
    """Hash-grid field with any single-pass sampler (uniform, occupancy grid, PPO)."""

    def __init__(self, field: nn.Module, sampler: Sampler):
        super().__init__()
        self.field = field
        self.sampler = sampler

    def render_rays(self, rays: RayBundle, background: torch.Tensor) -> dict[str, torch.Tensor]:
        samples = self.sampler.sample(rays, density_fn=self.density_fn)
        out = shade(self.field, rays, samples, background)
        out["ray_samples"] = samples
        return out

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        groups = [
            {"params": self.field.grid_parameters(), "lr": lr, "eps": eps, "weight_decay": 0.0, "name": "grid"},
            {"params": self.field.mlp_parameters(), "lr": lr, "eps": eps, "weight_decay": weight_decay_mlp, "name": "mlp"},
        ]
        # A learning sampler (PPO) brings its own optimiser: its parameters are not in these groups.
        return groups


class VanillaNeRFModel(Model):
    """The original NeRF: a coarse and a fine network, hierarchical sampling, both supervised."""

    def __init__(self, coarse: nn.Module, fine: nn.Module, sampler: HierarchicalSampler):
        super().__init__()
        self.coarse = coarse
        self.field = fine
        self.sampler = sampler

    def density_fn(self, x: torch.Tensor) -> torch.Tensor:
        return self.coarse.density(x)

    def render_rays(self, rays: RayBundle, background: torch.Tensor) -> dict[str, torch.Tensor]:
        coarse_samples = self.sampler.sample(rays)
        coarse = shade(self.coarse, rays, coarse_samples, background)
        fine_samples = self.sampler.fine_samples(rays, coarse_samples, coarse["weights"].detach())
        out = shade(self.field, rays, fine_samples, background)
        out["rgb_coarse"] = coarse["rgb"]
        # Samples per ray counts every network evaluation: 64 coarse + 192 fine.
        out["samples_per_ray"] = coarse["samples_per_ray"] + out["samples_per_ray"]
        out["ray_samples"] = fine_samples
        return out

    def training_loss(self, out: dict, target: torch.Tensor) -> torch.Tensor:
        return torch.mean((out["rgb"] - target) ** 2) + torch.mean((out["rgb_coarse"] - target) ** 2)

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        return [{"params": list(self.coarse.parameters()) + list(self.field.parameters()), "lr": lr, "eps": eps,
                 "weight_decay": weight_decay_mlp, "name": "mlp"}]

    def update(self, step: int, **kwargs) -> dict[str, float]:
        return {}
