"""mip-NeRF 360's two regularisers (Barron et al. 2022), on dense (R, K) intervals of each ray:

- the **interlevel** loss (Eq. 13), which trains a proposal network's weights to bound the final
  weights from above, so that resampling from the proposal never misses a surface the field sees;
- the **distortion** loss (Eq. 15), which pulls each ray's weights into one compact peak, against
  floaters and the smear of a surface along the viewing direction;

the distortion loss on packed samples too (``packed_distortion_loss``: the occupancy grid's and the
PPO sampler's, which keep a different number of intervals on each ray), and the depth loss of rays
whose surface distance is known (``line_of_sight_loss``, on packed samples), and a colour term
on the rendered pixels alone (``chroma_loss``).

Both work in a ray's normalised distance ``s`` in [0, 1] (samplers/bins.py: the contracted layout's
measure on an unbounded scene), given as interval edges (R, K+1) beside weights (R, K). The tests hold
each to a brute-force double loop over intervals.
"""

from __future__ import annotations

import torch

from ppo_nerf.rays import RaySamples

EPS = 1e-7


def outer_bound(edges: torch.Tensor, proposal_edges: torch.Tensor, proposal_weights: torch.Tensor) -> torch.Tensor:
    """For each interval of ``edges`` (R, K+1), the summed proposal weight of every proposal interval
    (``proposal_edges`` (R, M+1), ``proposal_weights`` (R, M)) that overlaps it: (R, K).

    The intervals overlapping [a, b) are those from the one holding a to the one holding b, found
    by a binary search of each end in the proposal's edges; a prefix sum gives their total."""
    m = proposal_weights.shape[1]
    cum = torch.cat([torch.zeros_like(proposal_weights[:, :1]), torch.cumsum(proposal_weights, 1)], 1)  # (R, M+1)
    lo = (torch.searchsorted(proposal_edges.contiguous(), edges[:, :-1].contiguous(), right=True) - 1).clamp(0, m - 1)
    hi = (torch.searchsorted(proposal_edges.contiguous(), edges[:, 1:].contiguous(), right=False) - 1).clamp(0, m - 1)
    hi = torch.maximum(hi, lo)
    return cum.gather(1, hi + 1) - cum.gather(1, lo)


def interlevel_loss(edges: torch.Tensor, weights: torch.Tensor, proposal_edges: torch.Tensor,
                    proposal_weights: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's L_prop: sum_i max(0, w_i - bound_i)^2 / w_i per ray, averaged over rays.

    edges (R, K+1), weights (R, K): the final samples (their gradient is stopped: only the proposal
    learns from this); proposal_edges (R, M+1), proposal_weights (R, M). -> () scalar."""
    w = weights.detach()
    bound = outer_bound(edges.detach(), proposal_edges.detach(), proposal_weights)
    return ((w - bound).clamp_min(0.0) ** 2 / (w + EPS)).sum(1).mean()


def distortion_loss(edges: torch.Tensor, weights: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's L_dist per ray, averaged over rays: edges (R, K+1), weights (R, K) -> ().

        sum_{i,j} w_i w_j |m_i - m_j|  +  1/3 sum_i w_i^2 (s_{i+1} - s_i)

    with m the intervals' midpoints. The double sum in O(K): along a sorted ray it is twice
    sum_i w_i (m_i W_<i - (w m)_<i), with W_<i and (w m)_<i exclusive prefix sums."""
    mid = 0.5 * (edges[:, 1:] + edges[:, :-1])  # (R, K)
    wm = weights * mid
    w_before = torch.cumsum(weights, 1) - weights
    wm_before = torch.cumsum(wm, 1) - wm
    pairs = 2.0 * (weights * (mid * w_before - wm_before)).sum(1)
    own = (weights ** 2 * (edges[:, 1:] - edges[:, :-1])).sum(1) / 3.0
    return (pairs + own).mean()


def packed_distortion_loss(ray_indices: torch.Tensor, s_starts: torch.Tensor, s_ends: torch.Tensor,
                           weights: torch.Tensor, n_rays: int) -> torch.Tensor:
    """``distortion_loss`` on packed intervals: ray_indices (S,) sorted (``RaySamples``), each
    interval's normalised edges s_starts, s_ends (S,) and weight (S,) -> () averaged over ``n_rays``.

    Equal to ``distortion_loss`` on the dense layout with a zero weight where an interval was left
    out, so it is the same loss whatever the sampler kept. The exclusive prefix sums restart at
    each ray: a running sum over all samples, less its value where the ray begins (in float64, as
    the running sum grows to the batch's whole weight)."""
    if len(weights) == 0:
        return weights.sum()
    mid = 0.5 * (s_starts + s_ends)
    wm = weights * mid
    w_excl = torch.cumsum(weights.double(), 0) - weights.double()  # (S,) over the whole batch
    wm_excl = torch.cumsum(wm.double(), 0) - wm.double()
    order = torch.arange(len(weights), device=weights.device)
    first = torch.full((n_rays,), len(weights) - 1, device=weights.device).scatter_reduce(
        0, ray_indices, order, "amin")[ray_indices]  # (S,) the index of each sample's ray's first sample
    w_before = (w_excl - w_excl[first]).to(weights.dtype)
    wm_before = (wm_excl - wm_excl[first]).to(weights.dtype)
    per_sample = 2.0 * weights * (mid * w_before - wm_before) + weights ** 2 * (s_ends - s_starts) / 3.0
    return weights.new_zeros(n_rays).index_add(0, ray_indices, per_sample).mean()


def line_of_sight_loss(samples: RaySamples, weights: torch.Tensor, depth: torch.Tensor, first: int,
                       margin: float) -> torch.Tensor:
    """The depth loss of rays of known depth: the weight each one puts before ``depth * (1 - margin)``
    or after ``depth * (1 + margin)``, averaged over those rays (0 when all of it sits at the known
    surface). Packed samples and their weights (S,); the rays of known depth are the batch's rays
    ``first`` onwards, ``depth`` (R - first,) their distances along the unit ray -> () scalar.

    A point triangulated from several photos is seen from this one: nothing stands in front of it
    (floaters) and the ray ends there (urban radiance fields' line-of-sight loss, in the weights)."""
    r = samples.ray_indices
    known = r >= first
    d = depth[(r - first).clamp_min(0)]  # (S,) each sample's ray depth (meaningless where not known)
    off = known & ((samples.t_ends <= d * (1.0 - margin)) | (samples.t_starts >= d * (1.0 + margin)))
    stray = torch.zeros(samples.n_rays, dtype=weights.dtype, device=weights.device).index_add(0, r, weights * off)
    return stray[first:].mean()


def chroma_loss(rgb: torch.Tensor, target: torch.Tensor) -> torch.Tensor:
    """The mean squared colour error (R, 3) with its grey part taken out: each pixel's error minus
    its mean over R, G, B, the part that a change of hue or saturation makes and one of brightness
    does not. Added to the photometric loss (``train.chroma_loss``), it weighs the chroma error
    above the luminance error, which otherwise dominates a scene's error and what the field learns
    first."""
    e = rgb - target  # (R, 3)
    return torch.mean((e - e.mean(-1, keepdim=True)) ** 2)
