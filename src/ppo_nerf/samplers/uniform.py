"""192 uniform intervals over each ray's segment inside the scene box (stratified jitter in training)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.samplers.base import DensityFn, Sampler
from ppo_nerf.space import contracted_edges, contracted_span


@dataclass
class UniformSamplerConfig:
    """Uniform sampling: how many intervals per ray, and whether training jitters them."""

    n_bins: int = 192
    """Number of equal intervals between the ray's entry into and exit from the scene box."""
    stratified: bool = True
    """Shift each training ray's bins by a random fraction of a bin (stratified sampling)."""


def uniform_bins(rays: RayBundle, n_bins: int, jitter: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense bin edges of every ray: t_starts, t_ends (R, K), clamped to [near, far].

    Equal in distance on a bounded scene's rays; on an unbounded scene's, equal in the contracted
    layout's measure (``space.contracted_edges``), so they grow with the distance from the box."""
    n = len(rays)
    i = torch.arange(n_bins, device=rays.origins.device, dtype=rays.near.dtype)  # (K,)
    shift = torch.zeros_like(rays.near)
    if jitter:
        shift = torch.rand(n, device=rays.near.device, dtype=rays.near.dtype) - 0.5
    if rays.unbounded:
        k = torch.arange(n_bins + 1, device=rays.origins.device, dtype=rays.near.dtype)
        edges = contracted_edges(rays, (k[None, :] + shift[:, None]) * (contracted_span(rays)[:, None] / n_bins))
        return edges[:, :-1], edges[:, 1:]  # (R, K) each, contiguous
    step = (rays.far - rays.near) / n_bins  # (R,)
    starts = rays.near[:, None] + (i[None, :] + shift[:, None]) * step[:, None]
    ends = starts + step[:, None]
    starts = torch.maximum(starts, rays.near[:, None])
    ends = torch.minimum(ends, rays.far[:, None])
    return starts, ends


def pack_dense(t_starts: torch.Tensor, t_ends: torch.Tensor, keep: torch.Tensor) -> RaySamples:
    """Pack the kept bins of a dense (R, K) layout; extras['bin_index'] records each sample's bin."""
    n, k = t_starts.shape
    keep = keep & (t_ends > t_starts)
    ray_idx, bin_idx = keep.nonzero(as_tuple=True)  # row-major, so sorted by ray then bin
    return RaySamples(ray_idx, t_starts[ray_idx, bin_idx], t_ends[ray_idx, bin_idx], n,
                      extras={"bin_index": bin_idx})


class UniformSampler(Sampler):
    """Every one of ``n_bins`` equal intervals of the ray's segment inside the scene box: the
    baseline that needs no state, and the candidates the other samplers choose from."""

    def __init__(self, cfg: UniformSamplerConfig):
        super().__init__()
        self.cfg = cfg

    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        starts, ends = uniform_bins(rays, self.cfg.n_bins, self.training and self.cfg.stratified)
        return pack_dense(starts, ends, torch.ones_like(starts, dtype=torch.bool))
