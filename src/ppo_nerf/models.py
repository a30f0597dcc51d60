"""Models: the scene's space, a field, a sampler (and what the sampler reads: the occupancy grid,
the PPO agent) and the volume renderer, composed into ``render_rays``.

A model owns one ``SceneSpace``: it makes the rays (clipped to the box, or out to the far plane
of an unbounded scene), and the field, the grid, the samplers and the agent hold that same object
rather than a box of their own.
"""

from __future__ import annotations

from typing import Optional

import torch
from torch import nn

from ppo_nerf.losses import distortion_loss, interlevel_loss
from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import volume_render
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.hierarchical import HierarchicalSampler
from ppo_nerf.samplers.occupancy import OccupancyGrid
from ppo_nerf.samplers.ppo_agent import PPOAgent
from ppo_nerf.samplers.proposal import ProposalSampler
from ppo_nerf.space import SceneSpace


class Model(nn.Module):
    """Common interface of every preset's model."""

    field: nn.Module
    sampler: Sampler
    grid: Optional[OccupancyGrid]
    """The occupancy grid the sampler reads, refreshed by the training loop (None where none is read)."""
    agent: Optional[PPOAgent]
    """The PPO agent whose policy is the sampler, updated by the training loop (None for other samplers)."""

    def __init__(self, space: SceneSpace):
        super().__init__()
        self.grid, self.agent = None, None
        # The parts were built over ``space`` and hold it: the model adopts it, its box as a buffer so
        # that moving the model moves it (not saved in the state dict: a checkpoint carries the box
        # beside the weights, pipeline.model_state).
        self.register_buffer("aabb", space.aabb.detach().clone().float(), persistent=False)
        self.space = space
        space.aabb = self.aabb

    def _apply(self, fn, *args, **kwargs):
        super()._apply(fn, *args, **kwargs)
        self.space.aabb = self.aabb  # every part holds this one SceneSpace: it follows the buffer
        return self

    def render_rays(self, rays: RayBundle, background: torch.Tensor) -> dict[str, torch.Tensor]:
        """rgb (R,3), opacity (R,), depth (R,), samples_per_ray (R,) (+ training extras)."""
        raise NotImplementedError

    def training_forward(self, rays: RayBundle, background: torch.Tensor, progress: float) -> dict:
        """``render_rays`` of a training batch; ``out["rollout"]`` is what the agent's update needs
        (None without an agent). ``progress``: the spent share of the training budget."""
        raise NotImplementedError

    def density_fn(self, x: torch.Tensor) -> torch.Tensor:
        return self.field.density(x)

    def training_loss(self, out: dict, target: torch.Tensor) -> torch.Tensor:
        return torch.mean((out["rgb"] - target) ** 2)

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        raise NotImplementedError


def shade(field: nn.Module, rays: RayBundle, samples: RaySamples, background: torch.Tensor) -> dict:
    if len(samples) == 0:
        # Nothing to evaluate (every ray misses or is culled): the background alone, still differentiable-safe.
        n = len(rays)
        bg = background.expand(n, 3) if background.dim() == 1 else background
        z = rays.origins.new_zeros(n)
        return {"rgb": bg.clone(), "opacity": z, "depth": z, "weights": z[:0],
                "samples_per_ray": torch.zeros(n, dtype=torch.long, device=z.device)}
    x = samples.positions(rays)
    sigma, rgb = field(x, rays.directions, ray_indices=samples.ray_indices, camera_indices=rays.camera_indices)
    return volume_render(samples, sigma, rgb, background)


class NGPModel(Model):
    """Hash-grid field with any single-pass sampler (uniform, occupancy grid, PPO)."""

    def __init__(self, space: SceneSpace, field: nn.Module, sampler: Sampler,
                 grid: Optional[OccupancyGrid] = None, agent: Optional[PPOAgent] = None):
        super().__init__(space)
        self.field = field
        self.sampler = sampler
        self.grid = grid
        self.agent = agent

    def render_rays(self, rays: RayBundle, background: torch.Tensor) -> dict[str, torch.Tensor]:
        samples = self.sampler.sample(rays, density_fn=self.density_fn)
        out = shade(self.field, rays, samples, background)
        out["ray_samples"] = samples
        return out

    def training_forward(self, rays: RayBundle, background: torch.Tensor, progress: float) -> dict:
        self.field.open_levels(progress)
        samples, rollout = self.sampler.sample_train(rays, self.density_fn, progress)
        out = shade(self.field, rays, samples, background)
        out["ray_samples"], out["rollout"] = samples, rollout
        return out

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        # The PPO agent brings its own optimiser: its parameters are not in these groups.
        groups = [
            {"params": self.field.grid_parameters(), "lr": lr, "eps": eps, "weight_decay": 0.0, "name": "grid"},
            {"params": self.field.mlp_parameters(), "lr": lr, "eps": eps, "weight_decay": weight_decay_mlp, "name": "mlp"},
        ]
        appearance = self.field.appearance_parameters()
        if appearance:  # the codes, undecayed: decay would pull every image to the mean appearance
            groups.append({"params": appearance, "lr": lr, "eps": eps, "weight_decay": 0.0, "name": "appearance"})
        return groups


class ProposalModel(NGPModel):
    """Hash-grid field sampled by proposal networks (samplers/proposal.py); the training loss adds
    mip-NeRF 360's interlevel loss (which trains the proposal networks) and its distortion loss."""

    sampler: ProposalSampler

    def training_forward(self, rays: RayBundle, background: torch.Tensor, progress: float) -> dict:
        self.field.open_levels(progress)
        samples, levels = self.sampler.sample_train(rays, self.density_fn, progress)
        out = shade(self.field, rays, samples, background)
        out["ray_samples"], out["rollout"], out["proposal_levels"] = samples, None, levels
        return out

    def training_loss(self, out: dict, target: torch.Tensor) -> torch.Tensor:
        c, samples = self.sampler.cfg, out["ray_samples"]
        s = samples.extras["s_edges"]  # (R, n+1)
        w = final_weights(samples, out["weights"], s.shape[1] - 1)  # (R, n)
        loss = torch.mean((out["rgb"] - target) ** 2)
        loss = loss + c.interlevel_weight * sum(interlevel_loss(s, w, ls, lw) for ls, lw in out["proposal_levels"])
        if c.distortion_weight > 0:
            loss = loss + c.distortion_weight * distortion_loss(s, w)
        return loss

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        return super().param_groups(lr, eps, weight_decay_mlp) + [
            {"params": list(self.sampler.parameters()), "lr": lr, "eps": eps, "weight_decay": 0.0, "name": "proposal"}]


def final_weights(samples: RaySamples, weights: torch.Tensor, n: int) -> torch.Tensor:
    """Packed weights (S,) of a sampler that gives every ray ``n`` intervals, on the dense (R, n)
    layout (zero where an empty interval was left out of the packing)."""
    dense = weights.new_zeros(samples.n_rays, n)
    return dense.index_put((samples.ray_indices, samples.extras["bin_index"]), weights)


class VanillaNeRFModel(Model):
    """The original NeRF: a coarse and a fine network, hierarchical sampling, both supervised."""

    def __init__(self, space: SceneSpace, coarse: nn.Module, fine: nn.Module, sampler: HierarchicalSampler):
        super().__init__(space)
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

    def training_forward(self, rays: RayBundle, background: torch.Tensor, progress: float) -> dict:
        return {**self.render_rays(rays, background), "rollout": None}

    def training_loss(self, out: dict, target: torch.Tensor) -> torch.Tensor:
        return torch.mean((out["rgb"] - target) ** 2) + torch.mean((out["rgb_coarse"] - target) ** 2)

    def param_groups(self, lr: float, eps: float, weight_decay_mlp: float) -> list[dict]:
        return [{"params": list(self.coarse.parameters()) + list(self.field.parameters()), "lr": lr, "eps": eps,
                 "weight_decay": weight_decay_mlp, "name": "mlp"}]
