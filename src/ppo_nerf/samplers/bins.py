"""The candidate intervals every sampler chooses from, and their packing: each ray's ``n_bins``
equal intervals (equal in the contracted layout's measure on an unbounded scene), and the kept
ones of a dense (R, K) layout packed into ``RaySamples``."""

from __future__ import annotations

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.space import contracted_edges, contracted_span


def uniform_bins(rays: RayBundle, n_bins: int, jitter: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense bin edges of every ray: t_starts, t_ends (R, K), clamped to [near, far].

    Equal in distance on a bounded scene's rays; on an unbounded scene's, equal in the contracted
    layout's measure (``space.contracted_edges``), so they grow with the distance from the box.
    ``jitter`` shifts each ray's bins by one random fraction of a bin (stratified sampling)."""
    n = len(rays)
    shift = torch.zeros_like(rays.near)
    if jitter:
        shift = torch.rand(n, device=rays.near.device, dtype=rays.near.dtype) - 0.5
    if rays.unbounded:
        k = torch.arange(n_bins + 1, device=rays.origins.device, dtype=rays.near.dtype)
        edges = contracted_edges(rays, (k[None, :] + shift[:, None]) * (contracted_span(rays)[:, None] / n_bins))
        return edges[:, :-1], edges[:, 1:]  # (R, K) each, contiguous
    i = torch.arange(n_bins, device=rays.origins.device, dtype=rays.near.dtype)  # (K,)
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


def all_bins(t_starts: torch.Tensor, t_ends: torch.Tensor) -> RaySamples:
    """Every interval of a dense layout, packed (the empty ones of rays that miss the box left out)."""
    return pack_dense(t_starts, t_ends, torch.ones_like(t_starts, dtype=torch.bool))
