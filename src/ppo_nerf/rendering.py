"""All of the volume-rendering maths, in one module (Max 1995; Mildenhall et al. 2020, Eq. 3), as
nerfacc's ``volrend.py`` holds it: opacity from density, transmittance, weights, compositing,
and early ray termination.

Two layouts:
- packed samples (``RaySamples``: every ray's kept intervals concatenated): what the field is
  evaluated on; segment sums per ray;
- dense (R, K) intervals with a mask: every candidate interval of each ray, what the PPO agent's
  counterfactual rewards, the transmittance rule and the tests' references work on.

``alpha_from_density`` is the one definition of an interval's opacity; the packed transmittance
(``render_weights``) and the dense one (``transmittance_dense``) are the same product in two layouts,
and the tests hold them equal.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples, points_along

DensityFn = Callable[[torch.Tensor], torch.Tensor]  # world positions (N, 3) -> sigma (N,)


def alpha_from_optical_depth(sigma_delta: torch.Tensor) -> torch.Tensor:
    """Opacity of an interval of optical depth sigma * delta: 1 - exp(-sigma * delta)."""
    return 1.0 - torch.exp(-sigma_delta)


def alpha_from_density(sigma: torch.Tensor, delta: torch.Tensor) -> torch.Tensor:
    """Opacity of an interval of length ``delta`` at density ``sigma``: 1 - exp(-sigma * delta)."""
    return alpha_from_optical_depth(sigma * delta)


# ---------------------------------------------------------------- packed samples
def ray_counts(ray_indices: torch.Tensor, n_rays: int) -> torch.Tensor:
    """Samples of each ray (R,) long: a scatter of known size (``bincount`` would size its output
    from the data, a host sync)."""
    return torch.zeros(n_rays, dtype=torch.long, device=ray_indices.device).scatter_add_(
        0, ray_indices, torch.ones_like(ray_indices))


def ray_offsets(ray_indices: torch.Tensor, n_rays: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Start offset and count of each ray's samples in a packed, ray-sorted array: (R,), (R,)."""
    counts = ray_counts(ray_indices, n_rays)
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
    """Weights w_i = T_i * alpha_i of packed samples, T_i = exp(-sum_{j<i} sigma_j delta_j).

    sigmas: (S,). Returns weights (S,), transmittance before each sample T_i (S,), alphas (S,).
    """
    sigma_delta = sigmas * (samples.t_ends - samples.t_starts)  # (S,), one product for both terms
    transmittance = torch.exp(-exclusive_segment_cumsum(sigma_delta, samples.ray_indices, samples.n_rays))
    alphas = alpha_from_optical_depth(sigma_delta)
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
    samples_per_ray = ray_counts(samples.ray_indices, n)
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": weights,
            "samples_per_ray": samples_per_ray}


def terminate_early(rays: RayBundle, starts: torch.Tensor, ends: torch.Tensor, keep: torch.Tensor,
                    density_fn: Optional[DensityFn], threshold: float, among: Optional[torch.Tensor] = None,
                    first_slice: int = 8) -> torch.Tensor:
    """Early ray termination on dense (R, K) ``starts``/``ends``/``keep``: ``terminate_early_packed`` on
    the kept intervals, returned as the new (R, K) mask (the caller packs it).

    ``among`` (R,) bool limits it to some rays (the PPO sampler's exploration rays); the others keep
    their mask. ``threshold <= 0`` or no ``density_fn`` returns ``keep`` itself.
    """
    if threshold <= 0 or density_fn is None:
        return keep
    keep = keep & (ends > starts)
    sel = keep if among is None else keep & among[:, None]  # (R, K) the intervals to decide
    ray_idx, bin_idx = sel.nonzero(as_tuple=True)  # row-major: sorted by ray, then by distance
    candidates = RaySamples(ray_idx, starts[ray_idx, bin_idx], ends[ray_idx, bin_idx], len(rays))
    visible = keep & ~sel  # what is not decided stays
    visible[ray_idx, bin_idx] = terminate_early_packed(rays, candidates, density_fn, threshold, keep.shape[1],
                                                       first_slice)
    return visible


def terminate_early_packed(rays: RayBundle, candidates: RaySamples, density_fn: DensityFn, threshold: float,
                           most_per_ray: int, first_slice: int = 8) -> torch.Tensor:
    """Early ray termination (Instant-NGP; nerfacc's ``render_visibility_from_density``): which of the
    packed ``candidates`` (S,) bool to keep, dropping every one whose transmittance in front of it is
    below ``threshold``, as it could add at most that much to the pixel.

    The density is evaluated front to back in slices of each ray's candidates (``first_slice`` of
    them, then twice as many each round), and a ray whose transmittance has fallen below
    ``threshold`` is not evaluated further: what lies behind an opaque surface (the far side of an
    object, the space behind a wall) costs no density evaluation. The samples kept are those of one
    pass over them all. A round costs one host sync (its ``nonzero``), and there are at most
    log2(K / first_slice + 1) rounds for ``most_per_ray`` = K candidates a ray at most (the sampler's
    bins), however many samples there are. Working
    on the packed candidates, not on a dense (R, K) layout, keeps each round's bookkeeping to the
    candidates: on a trained lego field, about 10 of a ray's 192 intervals (benchmarks/occupancy_walk.py).
    """
    n, ray_idx = candidates.n_rays, candidates.ray_indices
    offsets, _ = ray_offsets(ray_idx, n)
    rank = torch.arange(len(ray_idx), device=ray_idx.device) - offsets[ray_idx]  # (S,) place on its ray
    depth = torch.zeros(n, dtype=torch.float64, device=ray_idx.device)  # optical depth of each ray so far
    alive = torch.ones(n, dtype=torch.bool, device=ray_idx.device)
    visible = torch.zeros(len(ray_idx), dtype=torch.bool, device=ray_idx.device)  # never evaluated: dropped
    lo, width = 0, first_slice
    while lo < most_per_ray:  # no round past the last possible rank: that would be a sync for nothing
        part = ((rank >= lo) & (rank < lo + width) & alive[ray_idx]).nonzero(as_tuple=True)[0]  # one host sync
        if len(part) == 0:
            break
        r, t0, t1 = ray_idx[part], candidates.t_starts[part], candidates.t_ends[part]
        x = points_along(rays.origins[r], rays.directions[r], 0.5 * (t0 + t1))
        sigma_delta = (density_fn(x) * (t1 - t0)).double()
        before = depth[r] + exclusive_segment_cumsum(sigma_delta, r, n)
        visible[part] = torch.exp(-before) >= threshold
        depth = depth + accumulate(sigma_delta, r, n)
        alive = torch.exp(-depth) >= threshold
        lo, width = lo + width, 2 * width
    return visible


# ---------------------------------------------------------------- dense (R, K) intervals
def transmittance_dense(alphas: torch.Tensor) -> torch.Tensor:
    """T_i = prod_{j<i} (1 - alpha_j) along each row of (R, K) opacities (exclusive: in front of i)."""
    return torch.cumprod(torch.cat([torch.ones_like(alphas[:, :1]), 1.0 - alphas[:, :-1]], 1), 1)


def weights_from_optical_depth(sigma_delta: torch.Tensor) -> torch.Tensor:
    """Weights w_i = T_i * alpha_i of dense (R, K) optical depths sigma * delta, T_i =
    exp(-sum_{j<i} sigma_j delta_j): a sum, not ``transmittance_dense``'s product, so that its
    gradient never divides by 1 - alpha (what a learner that needs the gradient uses: the proposal
    networks)."""
    transmittance = torch.exp(-(torch.cumsum(sigma_delta, 1) - sigma_delta))
    return transmittance * alpha_from_optical_depth(sigma_delta)


def composite_dense(alphas: torch.Tensor, rgbs: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """Colour of dense intervals: alphas (R, K) (zero where an interval is skipped), rgbs (R, K, 3),
    background (3,) or (R, 3) -> (R, 3)."""
    w = transmittance_dense(alphas) * alphas
    return (w[..., None] * rgbs).sum(1) + (1.0 - w.sum(1))[:, None] * background


def render_dense_reference(t_starts: torch.Tensor, t_ends: torch.Tensor, sigmas: torch.Tensor, rgbs: torch.Tensor,
                           mask: torch.Tensor, background: torch.Tensor) -> dict[str, torch.Tensor]:
    """Plain reference of ``volume_render`` on a dense (R, K) layout; masked-out bins contribute nothing.

    t_starts, t_ends, sigmas, mask: (R, K); rgbs: (R, K, 3); background (3,).
    """
    alphas = torch.where(mask, alpha_from_density(sigmas, t_ends - t_starts), torch.zeros_like(sigmas))
    weights = transmittance_dense(alphas) * alphas  # (R, K)
    opacity = weights.sum(1)
    rgb = (weights[..., None] * rgbs).sum(1) + (1 - opacity)[:, None] * background
    depth = (weights * 0.5 * (t_starts + t_ends)).sum(1) / opacity.clamp_min(1e-10)
    return {"rgb": rgb, "opacity": opacity, "depth": depth, "weights": weights}
