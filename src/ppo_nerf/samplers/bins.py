"""The candidate intervals every sampler chooses from, and their packing: each ray's ``n_bins``
equal intervals (equal in the contracted layout's measure on an unbounded scene), the kept
ones of a dense (R, K) layout packed into ``RaySamples``, and the ray's normalised distance
``s`` in [0, 1] (that same measure over the ray's length) with inverse-transform resampling in it,
which the proposal sampler and the hierarchical one draw from."""

from __future__ import annotations

from typing import Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.space import contracted_edges, contracted_position, contracted_span


def bin_shift(rays: RayBundle, jitter: bool) -> torch.Tensor:
    """Each ray's shift of its bins (R,), in bins: one random fraction in [-0.5, 0.5) with ``jitter``
    (stratified sampling), else 0."""
    if jitter:
        return torch.rand(len(rays), device=rays.near.device, dtype=rays.near.dtype) - 0.5
    return torch.zeros_like(rays.near)


def uniform_bins(rays: RayBundle, n_bins: int, jitter: bool,
                 shift: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Dense bin edges of every ray: t_starts, t_ends (R, K), clamped to [near, far].

    Equal in distance on a bounded scene's rays; on an unbounded scene's, equal in the contracted
    layout's measure (``space.contracted_edges``), so they grow with the distance from the box.
    Each ray's bins are shifted by ``shift`` (R,) bins, or by ``bin_shift(rays, jitter)``."""
    n = len(rays)
    if shift is None:
        shift = bin_shift(rays, jitter)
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


def distances_from_unit(rays: RayBundle, s: torch.Tensor) -> torch.Tensor:
    """Distances along each ray (R, K) at normalised positions ``s`` (R, K) in [0, 1]: linear from
    near to far on a bounded scene, the contracted layout's measure on an unbounded one (the layout
    of ``uniform_bins``)."""
    if rays.unbounded:
        return contracted_edges(rays, s * contracted_span(rays)[:, None])
    return rays.near[:, None] + s * (rays.far - rays.near)[:, None]


def unit_from_distances(rays: RayBundle, t: torch.Tensor) -> torch.Tensor:
    """The inverse of ``distances_from_unit``: distances (R, K) -> normalised positions in [0, 1]."""
    if rays.unbounded:
        return contracted_position(rays, t) / contracted_span(rays)[:, None]
    return ((t - rays.near[:, None]) / (rays.far - rays.near).clamp_min(1e-10)[:, None]).clamp(0.0, 1.0)


def stratified_unit_edges(n_rays: int, n: int, jitter: bool, device: torch.device) -> torch.Tensor:
    """``n`` equal intervals of [0, 1] as edges (R, n+1); ``jitter`` shifts each ray's by one random
    fraction of an interval (clamped to [0, 1], as ``uniform_bins``)."""
    k = torch.arange(n + 1, device=device, dtype=torch.float32)
    shift = (torch.rand(n_rays, 1, device=device) - 0.5) if jitter else torch.zeros(n_rays, 1, device=device)
    return ((k[None, :] + shift) / n).clamp(0.0, 1.0)


def invert_cdf(edges: torch.Tensor, weights: torch.Tensor, u: torch.Tensor) -> torch.Tensor:
    """Inverse-transform sampling of a piecewise-constant pdf: edges (R, K+1), weights (R, K) (all
    positive: the caller pads them), u (R, n) in [0, 1] -> (R, n) positions, increasing where u is."""
    cdf = torch.cumsum(weights / weights.sum(-1, keepdim=True), -1)
    cdf = torch.cat([torch.zeros_like(cdf[:, :1]), cdf], -1)  # (R, K+1)
    idx = torch.searchsorted(cdf, u, right=True).clamp(1, cdf.shape[-1] - 1)
    c0, c1 = cdf.gather(-1, idx - 1), cdf.gather(-1, idx)
    e0, e1 = edges.gather(-1, idx - 1), edges.gather(-1, idx)
    frac = ((u - c0) / (c1 - c0).clamp_min(1e-10)).clamp(0, 1)
    return e0 + frac * (e1 - e0)
