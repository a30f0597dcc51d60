"""192 uniform intervals over each ray's segment inside the scene box (stratified jitter in training)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.bins import all_bins, uniform_bins


@dataclass
class UniformSamplerConfig:
    """Uniform sampling: how many intervals per ray, and whether training jitters them."""

    n_bins: int = 192
    """Number of equal intervals between the ray's entry into and exit from the scene box."""
    stratified: bool = True
    """Shift each training ray's bins by a random fraction of a bin (stratified sampling)."""


class UniformSampler(Sampler):
    """Every one of ``n_bins`` equal intervals of the ray's segment inside the scene box: the
    baseline that needs no state, and the candidates the other samplers choose from."""

    def __init__(self, cfg: UniformSamplerConfig):
        super().__init__()
        self.cfg = cfg

    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        return all_bins(*uniform_bins(rays, self.cfg.n_bins, self.training and self.cfg.stratified))
