"""The PPO sampling agent of PPO-NeRF as a sampler (paper Sec. 3.2-3.3), trained end to end with the field.

State: the ray's origin and direction through Fourier features (L=10 and L=4, Table 1); as a
measured extension, also the occupancy grid's 192 bits along the ray, so the agent can learn what
a grid cannot know (what lies behind the first surface). Action: 192 Bernoulli bits, sample or
skip each uniform interval of the ray's segment inside the scene box (the contracted layout's
intervals in an unbounded scene, space.py); a skipped interval has no density. Each ray is a
one-step episode.

Training (engine/trainer.py calls these by name):
1. ``sample_train``: every ray draws a stochastic mask from the policy; a scheduled fraction of
   rays ("exploration rays") is instead sampled policy-independently (occupancy grid or uniform),
   so the field keeps learning the space the policy skips (the co-training trap); it returns the
   samples and the rollout (the first ``rollout_rays`` rays, their states and actions);
2. the field renders the chosen intervals and the MSE trains it by backpropagation;
3. the model's occupancy grid is refreshed, and ``PPOAgent.update`` (samplers/ppo_agent.py)
   scores the rollout's every interval and takes the PPO step.

Inference (``sample``): a deterministic mask, probability > threshold, optionally with early termination.
"""

from __future__ import annotations

from typing import NamedTuple, Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn, terminate_early
from ppo_nerf.rl.bernoulli import bernoulli_log_prob, bernoulli_sample
from ppo_nerf.samplers.base import Sampler, hold
from ppo_nerf.samplers.bins import pack_dense, uniform_bins
from ppo_nerf.samplers.occupancy import OccupancyGrid
from ppo_nerf.samplers.ppo_agent import PPOAgent, PPORollout
from ppo_nerf.samplers.ppo_config import PPOSamplerConfig


class RayBins(NamedTuple):
    """The 192 candidate intervals of each ray and what the grid says of them, all (R, K)."""

    starts: torch.Tensor
    """Interval start distances."""
    ends: torch.Tensor
    """Interval end distances."""
    valid: torch.Tensor
    """Bool: the interval has positive length (inside the scene box)."""
    occupied: torch.Tensor
    """Bool: valid and its midpoint in an occupied grid cell (``valid`` where no grid is kept)."""
    grid_alpha: torch.Tensor
    """The grid's EMA opacity at the midpoint (zeros where no grid is kept)."""


def explore_fraction(cfg: PPOSamplerConfig, progress: float) -> float:
    """The share of exploration rays at ``progress`` (the spent share of the training budget): from
    ``explore_start`` down to ``explore_end`` over the first ``explore_decay`` of it."""
    frac = min(progress / cfg.explore_decay, 1.0) if cfg.explore_decay > 0 else 1.0
    return cfg.explore_start + (cfg.explore_end - cfg.explore_start) * frac


class PPOSampler(Sampler):
    """The agent's policy choosing each ray's intervals, over the model's occupancy grid (None where
    the config reads no grid: ``PPOSamplerConfig.uses_grid``). Agent and grid are the model's."""

    def __init__(self, cfg: PPOSamplerConfig, agent: PPOAgent, grid: Optional[OccupancyGrid]):
        super().__init__()
        self.cfg = cfg
        hold(self, "agent", agent)
        hold(self, "grid", grid)

    def bins(self, rays: RayBundle, jitter: bool) -> RayBins:
        """The rays' candidate intervals, with the grid's bits and opacities at their midpoints."""
        starts, ends = uniform_bins(rays, self.cfg.n_bins, jitter)
        valid = ends > starts
        if self.grid is not None:
            occupied, grid_alpha = self.grid.along(rays, starts, ends)
        else:
            occupied, grid_alpha = valid, torch.zeros_like(starts)
        return RayBins(starts, ends, valid, occupied, grid_alpha)

    def decidable(self, valid: torch.Tensor, occupied: torch.Tensor) -> torch.Tensor:
        return occupied if self.cfg.occupancy_gate else valid

    @torch.no_grad()
    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        starts, ends, valid, occupied, grid_alpha = self.bins(rays, self.training)
        logits = self.agent.logits(self.agent.states(rays, occupied, grid_alpha))
        keep = (torch.sigmoid(logits) > self.cfg.threshold) & self.decidable(valid, occupied)
        return pack_dense(starts, ends, terminate_early(rays, starts, ends, keep, density_fn, self.cfg.early_termination))

    @torch.no_grad()
    def sample_train(self, rays: RayBundle, density_fn: Optional[DensityFn], progress: float
                     ) -> tuple[RaySamples, PPORollout]:
        c = self.cfg
        starts, ends, valid, occupied, grid_alpha = self.bins(rays, jitter=True)
        states = self.agent.states(rays, occupied, grid_alpha)
        logits = self.agent.logits(states)
        allowed = self.decidable(valid, occupied)
        bits = bernoulli_sample(logits)
        greedy = torch.sigmoid(logits) > c.threshold
        n = len(rays)
        fraction = explore_fraction(c, progress)
        explore = torch.rand(n, device=logits.device) < fraction  # (R,)
        explore_keep = occupied if c.explore_sampler == "occupancy" else valid
        policy_keep = (greedy if c.field_mask == "greedy" else bits) & allowed
        keep = torch.where(explore[:, None], explore_keep, policy_keep)
        # Early termination on the exploration rays, exactly as the occupancy-grid sampler does, and on
        # the policy's rays as inference renders them: samples behind a surface would spend the step's
        # sample budget, and so its rays, on intervals no render reads.
        explore_et = c.occupancy.early_termination if c.explore_sampler == "occupancy" else 0.0
        if explore_et == c.early_termination:
            keep = terminate_early(rays, starts, ends, keep, density_fn, explore_et)
        else:
            keep = terminate_early(rays, starts, ends, keep, density_fn, explore_et, among=explore)
            keep = terminate_early(rays, starts, ends, keep, density_fn, c.early_termination, among=~explore)
        samples = pack_dense(starts, ends, keep)
        m = min(n, c.rollout_rays)
        rollout = PPORollout(rays=rays[:m], states=states[:m], bits=bits[:m], starts=starts[:m], ends=ends[:m],
                             allowed=allowed[:m], log_prob=bernoulli_log_prob(logits[:m], bits[:m]),
                             policy_spr=(bits & allowed).float().sum(1).mean(),
                             greedy_spr=(greedy & allowed).float().sum(1).mean(), explore_fraction=fraction)
        return samples, rollout
