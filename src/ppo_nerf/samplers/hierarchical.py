"""Hierarchical sampling of the original NeRF: 64 stratified coarse samples, then 128 fine samples
drawn from the coarse weights by inverse-transform sampling (Mildenhall et al. 2020, Sec. 5.2)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.bins import all_bins, invert_cdf, uniform_bins


@dataclass
class HierarchicalSamplerConfig:
    """Samples per ray of the original NeRF's coarse and fine passes."""

    n_coarse: int = 64
    """Stratified samples per ray evaluated by the coarse network."""
    n_fine: int = 128
    """Extra samples per ray drawn from the coarse weights for the fine network."""


def sample_pdf(edges: torch.Tensor, weights: torch.Tensor, n: int, deterministic: bool) -> torch.Tensor:
    """Inverse-transform samples of a piecewise-constant pdf.

    edges: (R, K+1) bin edges, weights: (R, K) -> (R, n) sorted distances.
    """
    w = weights + 1e-5  # no zero-probability bins: keeps the inverse well defined
    if deterministic:
        u = torch.linspace(0.0, 1.0, n, device=edges.device).expand(edges.shape[0], n).contiguous()
    else:
        u = torch.rand(edges.shape[0], n, device=edges.device)
    return invert_cdf(edges, w, u)


class HierarchicalSampler(Sampler):
    """``sample`` gives the coarse samples; ``fine_samples`` the union of coarse and fine ones."""

    def __init__(self, cfg: HierarchicalSamplerConfig):
        super().__init__()
        self.cfg = cfg

    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        return all_bins(*uniform_bins(rays, self.cfg.n_coarse, self.training))

    @torch.no_grad()
    def fine_samples(self, rays: RayBundle, coarse: RaySamples, coarse_weights: torch.Tensor) -> RaySamples:
        r, k = len(rays), self.cfg.n_coarse
        # Rays that miss the box have no coarse samples; give them empty intervals at `near`.
        w = torch.zeros(r, k, device=rays.origins.device)
        w[coarse.ray_indices, coarse.extras["bin_index"]] = coarse_weights
        starts, _ = uniform_bins(rays, k, False)
        step = ((rays.far - rays.near) / k)[:, None]
        edges = torch.cat([starts, starts[:, -1:] + step], -1).clamp_max(rays.far[:, None])
        t_fine = sample_pdf(edges, w, self.cfg.n_fine, deterministic=not self.training)
        t_coarse = 0.5 * (coarse_dense(coarse, r, k, "t_starts") + coarse_dense(coarse, r, k, "t_ends"))
        t_all, _ = torch.sort(torch.cat([t_coarse, t_fine], -1), -1)  # (R, K + n_fine) sample points
        t_all = torch.minimum(torch.maximum(t_all, rays.near[:, None]), rays.far[:, None])
        # Intervals around the sorted points: midpoints between neighbours, clamped to the segment.
        mids = 0.5 * (t_all[:, 1:] + t_all[:, :-1])
        lo = torch.cat([rays.near[:, None], mids], -1)
        hi = torch.cat([mids, rays.far[:, None]], -1)
        return all_bins(lo, hi)


def coarse_dense(samples: RaySamples, n_rays: int, k: int, name: str) -> torch.Tensor:
    """A packed attribute back on the dense (R, K) layout (near-filled where a ray has no samples)."""
    out = torch.zeros(n_rays, k, device=samples.t_starts.device)
    out[samples.ray_indices, samples.extras["bin_index"]] = getattr(samples, name)
    return out
