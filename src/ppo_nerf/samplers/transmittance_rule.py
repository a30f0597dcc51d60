"""A closed-form rule on the PPO agent's own input: the occupancy grid's opacities along the ray.

Keep interval i where the grid's opacity there exceeds ``tau`` and the transmittance of the kept
intervals in front of it, T_i = prod_{kept j < i} (1 - alpha_j), still exceeds ``epsilon``. It asks
what a learned policy adds beyond a rule that reads the same state: the same-field comparison
(`ppo-nerf samplers`) puts both on one plot.
"""

from __future__ import annotations

from typing import Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn, terminate_early, transmittance_dense
from ppo_nerf.samplers.base import Sampler, hold
from ppo_nerf.samplers.bins import pack_dense, uniform_bins
from ppo_nerf.samplers.occupancy import OccupancyGrid


def rule_mask(alpha: torch.Tensor, occupied: torch.Tensor, tau: float, epsilon: float) -> torch.Tensor:
    """(R, K) bool: occupied intervals with opacity above ``tau`` whose kept-intervals transmittance in
    front of them is above ``epsilon`` (``alpha`` (R, K) in [0, 1])."""
    dense = occupied & (alpha > tau)
    a = torch.where(dense, alpha, torch.zeros_like(alpha)).clamp(0.0, 1.0)
    return dense & (transmittance_dense(a) > epsilon)


class TransmittanceRuleSampler(Sampler):
    """The rule over a trained run's grid (shared, not copied): 192 uniform intervals, the grid's EMA
    opacity at each midpoint, ``rule_mask``, then optional early termination on the field's density."""

    def __init__(self, grid: OccupancyGrid, tau: float, epsilon: float, n_bins: int = 192,
                 early_termination: float = 0.0):
        super().__init__()
        hold(self, "grid", grid)
        self.tau, self.epsilon = tau, epsilon
        self.n_bins, self.early_termination = n_bins, early_termination

    @torch.no_grad()
    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        starts, ends = uniform_bins(rays, self.n_bins, jitter=False)
        occupied, alpha = self.grid.along(rays, starts, ends)
        keep = rule_mask(alpha, occupied, self.tau, self.epsilon)
        return pack_dense(starts, ends, terminate_early(rays, starts, ends, keep, density_fn, self.early_termination))
