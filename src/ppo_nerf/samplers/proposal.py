"""The proposal-network sampler of mip-NeRF 360 and nerfacto (nerfacc's ``PropNetEstimator``).

Small density-only hash grids ("proposal networks") say where along a ray the surfaces are, so the
field is evaluated at a few samples there and nowhere else:

    s: each ray's normalised distance in [0, 1] (samplers/bins.py; the contracted measure outdoors)
    level 0: proposal_samples[0] equal intervals of s -> proposal network 0's density -> weights w_0
    level i: proposal_samples[i] intervals drawn from w_{i-1} (inverse transform) -> network i -> w_i
    final:   n_samples intervals drawn from the last w -> the field (the only colour evaluation)

Each network learns from the interlevel loss alone (losses.py): its weights must bound the field's
final weights from above, so a surface the field sees is never skipped. Early in training the
weights are flattened (raised to a power that rises from 0 to 1), so the samples start spread out
while the networks know nothing yet (nerfacto's annealing).

``sample_train`` returns, beside the samples, what the losses need: every level's edges and weights
(with their gradient to the networks) and the final edges.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Optional

import torch
from torch import nn

from ppo_nerf.encodings.hash_grid import HashGridConfig, HashGridEncoding
from ppo_nerf.fields.activations import trunc_exp
from ppo_nerf.mlp import mlp
from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn, weights_from_optical_depth
from ppo_nerf.samplers.base import Sampler
from ppo_nerf.samplers.bins import all_bins, distances_from_unit, invert_cdf, stratified_unit_edges
from ppo_nerf.space import SceneSpace


@dataclass
class ProposalSamplerConfig:
    """The proposal networks and how many samples each level draws (nerfacto's defaults, fewer samples
    for a CPU)."""

    proposal_samples: tuple = (128, 64)
    """Intervals per ray at each proposal level, coarse to fine: the first equal in s, each next one
    drawn from the previous level's weights; one proposal network per level."""
    n_samples: int = 32
    """Intervals per ray drawn from the last proposal's weights, where the field is evaluated."""
    max_resolutions: tuple = (128, 256)
    """N_max of each proposal network's hash grid, one per level (coarse levels need no fine grid)."""
    n_levels: int = 5
    """L of every proposal network's hash grid (N_min 16, F = 2)."""
    log2_hashmap_size: int = 17
    """log2 of T of every proposal network's hash grid (small: density only, and cheap on a CPU)."""
    hidden_dim: int = 16
    """Width of each proposal network's single hidden layer (density only, no colour)."""
    density_bias: float = -1.0
    """Added to a proposal network's density pre-activation, so it starts nearly empty like the field."""
    padding: float = 0.01
    """Added to every interval's weight before resampling, so no interval's chance is zero: a share
    of each level's samples spreads over the whole ray (nerfstudio's histogram padding)."""
    anneal_share: float = 0.1
    """Over this share of the training budget the weights' exponent rises from 0 (uniform) to 1."""
    anneal_slope: float = 10.0
    """How fast the exponent rises early (nerfacto's bias function; 1 is linear)."""
    interlevel_weight: float = 1.0
    """Weight of the interlevel loss in the training loss."""
    distortion_weight: float = 0.002
    """Weight of mip-NeRF 360's distortion loss on the field's final weights (0: off)."""


class ProposalNetwork(nn.Module):
    """Density only: a small hash grid over the model's space, one hidden layer, truncated exp."""

    def __init__(self, grid: HashGridConfig, hidden_dim: int, density_bias: float, space: SceneSpace):
        super().__init__()
        self.space = space  # the model's (models.Model)
        self.encoding = HashGridEncoding(grid)
        self.mlp = mlp(self.encoding.out_dim, hidden_dim, 1, 1)
        self.density_bias = density_bias

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> density (N,)."""
        return trunc_exp(self.mlp(self.encoding(self.space.to_unit(x)))[:, 0] + self.density_bias)


def anneal_exponent(progress: float, share: float, slope: float) -> float:
    """nerfacto's schedule: 0 at the start, 1 after ``share`` of the budget, rising fast early."""
    x = min(max(progress / share, 0.0), 1.0) if share > 0 else 1.0
    return slope * x / ((slope - 1.0) * x + 1.0)


def proposal_weights(network: ProposalNetwork, rays: RayBundle, s_edges: torch.Tensor) -> torch.Tensor:
    """A proposal network's volume-rendering weights on intervals of s (R, K+1) -> (R, K)."""
    t = distances_from_unit(rays, s_edges)  # (R, K+1)
    sigma = network(rays.midpoints(t[:, :-1], t[:, 1:]).reshape(-1, 3)).view(t.shape[0], -1)  # (R, K)
    return weights_from_optical_depth(sigma * (t[:, 1:] - t[:, :-1]))


def resample(s_edges: torch.Tensor, weights: torch.Tensor, n: int, jitter: bool, padding: float,
             exponent: float) -> torch.Tensor:
    """``n`` intervals (edges (R, n+1)) drawn from weights (R, K) on edges (R, K+1): equal steps of the
    padded, annealed weights' cumulative distribution (jittered per ray), mapped back to s."""
    u = stratified_unit_edges(s_edges.shape[0], n, jitter, s_edges.device)
    return invert_cdf(s_edges, weights.detach().clamp_min(0.0) ** exponent + padding, u)


class ProposalSampler(Sampler):
    """mip-NeRF 360's proposal sampling (module docstring); owns its proposal networks."""

    def __init__(self, cfg: ProposalSamplerConfig, space: SceneSpace):
        super().__init__()
        if len(cfg.max_resolutions) != len(cfg.proposal_samples):
            raise ValueError(f"one proposal network per level: {len(cfg.max_resolutions)} max_resolutions for "
                             f"{len(cfg.proposal_samples)} levels")
        self.cfg = cfg
        grids = [HashGridConfig(n_levels=cfg.n_levels, n_features_per_level=2, log2_hashmap_size=cfg.log2_hashmap_size,
                                base_resolution=16, max_resolution=r) for r in cfg.max_resolutions]
        self.networks = nn.ModuleList(ProposalNetwork(g, cfg.hidden_dim, cfg.density_bias, space) for g in grids)

    def _propose(self, rays: RayBundle, jitter: bool, exponent: float
                 ) -> tuple[torch.Tensor, list[tuple[torch.Tensor, torch.Tensor]]]:
        """The final s edges (R, n_samples+1) and every level's (s edges, weights)."""
        c = self.cfg
        s = stratified_unit_edges(len(rays), c.proposal_samples[0], jitter, rays.origins.device)
        levels = []
        for i, network in enumerate(self.networks):
            w = proposal_weights(network, rays, s)
            levels.append((s, w))
            n_next = c.proposal_samples[i + 1] if i + 1 < len(c.proposal_samples) else c.n_samples
            s = resample(s, w, n_next, jitter, c.padding, exponent)
        return s, levels

    def _samples(self, rays: RayBundle, s: torch.Tensor) -> RaySamples:
        t = distances_from_unit(rays, s)
        samples = all_bins(t[:, :-1], t[:, 1:])
        samples.extras["s_edges"] = s
        return samples

    @torch.no_grad()
    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        s, _ = self._propose(rays, self.training, 1.0)
        return self._samples(rays, s)

    def sample_train(self, rays: RayBundle, density_fn: Optional[DensityFn], progress: float
                     ) -> tuple[RaySamples, Optional[Any]]:
        c = self.cfg
        s, levels = self._propose(rays, True, anneal_exponent(progress, c.anneal_share, c.anneal_slope))
        return self._samples(rays, s), levels
