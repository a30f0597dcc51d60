"""Volume rendering over packed samples (Max 1995; Mildenhall et al. 2020, Eq. 3).

The fast path works on packed samples with segment sums; ``render_dense_reference`` is the
plain (R, K) implementation the tests hold it equal to.
"""

from __future__ import annotations

import torch

from ppo_nerf.rays import RaySamples


def ray_offsets(ray_indices: torch.Tensor, n_rays: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Start offset and count of each ray's samples in a packed, ray-sorted array: (R,), (R,)."""
    counts = torch.bincount(ray_indices, minlength=n_rays)
    starts = torch.cumsum(counts, 0) - counts
    return starts, counts


def exclusive_segment_cumsum(values: torch.Tensor, ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Per-ray exclusive prefix sum of packed (S,) values.

    A global cumsum in float64 minus each ray's starting total: exact enough for millions of
    samples, and differentiable.
    """
    if values.numel() == 0:
        return values
    cs = torch.cumsum(values.double(), 0)  # (S,)
    starts, counts = ray_offsets(ray_indices, n_rays)
    # total before each ray's first sample
    before = torch.where(starts > 0, cs[(starts - 1).clamp_min(0)], torch.zeros_like(cs[:1]).expand(n_rays))
    excl = cs - values.double() - before[ray_indices]
    return excl.to(values.dtype)


def render_weights(samples: RaySamples, sigmas: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Weights w_i = T_i * (1 - exp(-sigma_i * delta_i)) of packed samples.

    sigmas: (S,). Returns weights (S,), transmittance before each sample T_i (S,), alphas (S,).
    """
    delta = samples.t_ends - samples.t_starts
    sigma_delta = sigmas * delta  # (S,)
    transmittance = torch.exp(-exclusive_segment_cumsum(sigma_delta, samples.ray_indices, samples.n_rays))
    alphas = 1.0 - torch.exp(-sigma_delta)
    return transmittance * alphas, transmittance, alphas


def accumulate(values: torch.Tensor, ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Sum packed (S, C) or (S,) values per ray: (R, C) or (R,)."""
    out = values.new_zeros((n_rays,) + values.shape[1:])
    return out.index_add(0, ray_indices, values)


def volume_render(samples: RaySamples, sigmas: torch.Tensor, rgbs: torch.Tensor,
                  background: torch.Tensor) -> dict[str, torch.Tensor]:
    """Composite packed samples front to back onto a background.

    sigmas: (S,), rgbs: (S, 3), background: (3,) or (R, 3).
    Returns rgb (R,3), opacity (R,), depth (R,) (expected distance, normalised by opacity),
    weights (S,), samples_per_ray (R,).
    """
    n = samples.n_rays
    weights, _, _ = render_weights(samples, sigmas)
    opacity = accumulate(weights, samples.ray_indices, n)  # (R,)
    rgb = accumulate(weights[:, None] * rgbs, samples.ray_indices, n)  # (R, 3)
    t_mid = 0.5 * (samples.t_starts + samples.t_ends)
    depth = accumulate(weights * t_mid, samples.ray_indices, n) / opacity.clamp_min(1e-10)
    rgb = rgb + (1.0 - opacity)[:, None] * background
    samples_per_ray = torch.bincount(samples.ray_indices, minlength=n)
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": weights,
            "samples_per_ray": samples_per_ray}


def render_dense_reference(t_starts: torch.Tensor, t_ends: torch.Tensor, sigmas: torch.Tensor, rgbs: torch.Tensor,
                           mask: torch.Tensor, background: torch.Tensor) -> dict[str, torch.Tensor]:
    """Plain reference on a dense (R, K) layout; masked-out bins contribute nothing.

    t_starts, t_ends, sigmas, mask: (R, K); rgbs: (R, K, 3); background (3,).
    """
    sigma_delta = torch.where(mask, sigmas * (t_ends - t_starts), torch.zeros_like(sigmas))
    alphas = 1.0 - torch.exp(-sigma_delta)
    trans = torch.cumprod(torch.cat([torch.ones_like(alphas[:, :1]), 1.0 - alphas[:, :-1]], 1), 1)
    weights = trans * alphas  # (R, K)
    opacity = weights.sum(1)
    rgb = (weights[..., None] * rgbs).sum(1) + (1 - opacity)[:, None] * background
    depth = (weights * 0.5 * (t_starts + t_ends)).sum(1) / opacity.clamp_min(1e-10)
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": weights}
