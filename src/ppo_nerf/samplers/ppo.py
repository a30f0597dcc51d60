"""The PPO sampling agent of PPO-NeRF (paper Sec. 3.2-3.3), trained end to end with the field.

State: the ray's origin and direction through Fourier features (L=10 and L=4, Table 1); as a
measured extension, also the occupancy grid's 192 bits along the ray, so the agent can learn what
a grid cannot know (what lies behind the first surface). Action: 192 Bernoulli bits, sample or
skip each uniform interval of the ray's segment inside the scene box (the contracted layout's
intervals in an unbounded scene, space.py); a skipped interval has no density. Each ray is a
one-step episode.

Training (`sample` in train mode, then `update` after the field's optimiser step):
1. every ray draws a stochastic mask from the policy; a scheduled fraction of rays ("exploration
   rays") is instead sampled policy-independently (occupancy grid or uniform), so the field keeps
   learning the space the policy skips (the co-training trap);
2. the field renders the chosen intervals and the MSE trains it by backpropagation (the trainer);
3. for up to `rollout_rays` rays the field is evaluated once at every candidate interval without
   gradient, so the reward of the sampled mask and of each single-bit flip is a cheap re-composite;
   the reward combines that MSE with the sampling ratio (Eq. 1, or the additive alternative);
4. PPO (per-bit clipping, entropy per bit) updates the actor and critic on those rays.

Inference: a deterministic mask, probability > threshold, optionally with early termination.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field
from typing import NamedTuple, Optional

import torch
from torch import nn

from ppo_nerf import collectives
from ppo_nerf.encodings.frequency import frequency_encode
from ppo_nerf.mlp import mlp
from ppo_nerf.rays import RayBundle, RaySamples, points_along
from ppo_nerf.rl.bernoulli import bernoulli_log_prob, bernoulli_sample
from ppo_nerf.rl.counterfactual import flip_rewards
from ppo_nerf.rl.ppo import PPOConfig, Rollout, ppo_update
from ppo_nerf.rl.rewards import REWARDS
from ppo_nerf.samplers.base import DensityFn, Sampler, terminate_early
from ppo_nerf.samplers.occupancy import OccupancyGridConfig, OccupancyGridSampler
from ppo_nerf.samplers.uniform import pack_dense, uniform_bins


@dataclass
class PPOSamplerConfig:
    """The PPO sampling agent: its state, action, networks, reward, advantages, exploration and update
    (docs/ppo.md says which settings are the paper's and which are this project's)."""

    n_bins: int = 192
    """Uniform candidate intervals per ray (the action has one bit each)."""
    pos_freqs: int = 10
    """Fourier-feature frequencies L of the ray origin (Table 1: 10)."""
    dir_freqs: int = 4
    """Fourier-feature frequencies L of the ray direction (Table 1: 4)."""
    occupancy_state: str = "alpha"
    """Extra state beyond the paper's, read from the occupancy grid at the 192 interval midpoints:
    "none" (the paper's state), "bits" (occupied or not) or "alpha" (the grid's EMA opacity of the
    cell, a coarse density estimate)."""
    occupancy_gate: bool = True
    """Never sample an interval whose midpoint lies in an empty grid cell (its bit is then not a decision)."""
    hidden_dim: int = 128
    """Width of the actor's hidden layers."""
    hidden_layers: int = 2
    """Hidden layers of the actor (the critic has two of 64)."""
    init_rate: float = 0.5
    """Initial probability of sampling each interval (the actor's output bias)."""
    threshold: float = 0.3
    """At inference (and for the greedy field mask) an interval is sampled where its probability
    exceeds this: below 0.5 because missing a surface interval costs far more than an extra sample."""
    reward: str = "additive"
    """"paper" (Eq. 1, rounding included) or "additive" (-alpha*MSE - cost*S, no rounding)."""
    alpha: float = 1000.0
    """Rendering-fidelity weight alpha (Table 1: 1000)."""
    beta: float = 10.0
    """Sampling-efficiency weight beta of the paper's reward (Table 1: 10)."""
    cost: float = 3.0
    """Cost per unit sampling ratio of the additive reward: each sampled interval costs cost/192
    (docs/ppo.md: 3 beat 5 and 10 on lego)."""
    advantage: str = "counterfactual"
    """"counterfactual": per-bit R(m) - R(m with the bit flipped); "ray": R - V(s) for every bit."""
    rollout_rays: int = 1024
    """Rays per step whose every interval is evaluated (no gradient) for the PPO update."""
    update_every: int = 2
    """Training steps between PPO updates (each update is 4 x 4 minibatch steps; every second field
    step keeps the policy converged and gives the field 35 % more steps in a time budget)."""
    lr: float = 1e-3
    """Adam learning rate of the actor and critic."""
    explore_start: float = 1.0
    """Fraction of training rays sampled policy-independently (exploration rays) at the start of training."""
    explore_end: float = 0.25
    """Fraction of exploration rays once the decay is over; it stays there to the end."""
    explore_decay: float = 0.3
    """Share of the training budget (steps or time) over which the exploration fraction falls
    linearly from ``explore_start`` to ``explore_end`` (0: ``explore_end`` from the start)."""
    explore_sampler: str = "occupancy"
    """Policy-independent sampler of the exploration rays: "occupancy" or "uniform"."""
    field_mask: str = "greedy"
    """Which mask the field trains on for policy rays: "greedy" (probability > threshold, what
    inference renders) or "sampled" (the stochastic action itself, as in the paper's loop). The
    PPO reward always scores the sampled action, from the rollout's full evaluation."""
    early_termination: float = 0.0
    """At inference, drop intervals behind transmittance below this (0: the mask alone decides)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """The PPO update."""
    occupancy: OccupancyGridConfig = field(default_factory=OccupancyGridConfig)
    """The grid used for gating, the extended state and exploration rays."""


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


@dataclass
class PPORollout:
    """What ``sample`` keeps of a training batch for the PPO update after the field's step: the first
    ``rollout_rays`` rays, their states and the action drawn for them."""

    rays: RayBundle
    """The rollout rays (M of them)."""
    states: torch.Tensor
    """(M, D) policy inputs."""
    bits: torch.Tensor
    """(M, K) bool, the sampled action."""
    starts: torch.Tensor
    """(M, K) interval starts."""
    ends: torch.Tensor
    """(M, K) interval ends."""
    allowed: torch.Tensor
    """(M, K) bool, the intervals whose bit is a decision (valid, and occupied where the grid gates)."""
    log_prob: torch.Tensor
    """(M, K) per-bit log-probabilities of ``bits`` when drawn."""
    policy_spr: float
    """Mean sampled intervals per ray of the stochastic action, over the whole batch."""
    greedy_spr: float
    """Mean sampled intervals per ray of the greedy mask, over the whole batch."""


class PPOSampler(Sampler):
    """The PPO agent as a sampler: a policy (actor) that reads a ray's state and outputs one
    Bernoulli probability per interval, a critic for its value, their own Adam, and the occupancy
    grid it reads (module docstring: the training loop; docs/ppo.md: the study behind the defaults).
    """

    def __init__(self, cfg: PPOSamplerConfig, aabb: torch.Tensor, unbounded: bool = False):
        super().__init__()
        if cfg.reward not in REWARDS:
            raise ValueError(f"unknown reward {cfg.reward!r}: choose one of {', '.join(REWARDS)}")
        if cfg.field_mask not in ("greedy", "sampled"):
            raise ValueError(f"unknown field_mask {cfg.field_mask!r}: greedy or sampled")
        if cfg.advantage not in ("counterfactual", "ray"):
            raise ValueError(f"unknown advantage {cfg.advantage!r}: counterfactual or ray")
        self.cfg = cfg
        self.register_buffer("aabb", aabb.clone().float())
        if cfg.occupancy_state not in ("none", "bits", "alpha"):
            raise ValueError(f"unknown occupancy_state {cfg.occupancy_state!r}: none, bits or alpha")
        self.uses_grid = cfg.occupancy_state != "none" or cfg.occupancy_gate or cfg.explore_sampler == "occupancy"
        self.grid = OccupancyGridSampler(cfg.occupancy, aabb, unbounded)
        self.state_dim = 3 * (1 + 2 * cfg.pos_freqs) + 3 * (1 + 2 * cfg.dir_freqs) + (cfg.n_bins if cfg.occupancy_state != "none" else 0)
        # CleanRL's initialisation, a small actor head: the start is near the bias (init_rate everywhere).
        self.actor = mlp(self.state_dim, cfg.hidden_dim, cfg.hidden_layers, cfg.n_bins, out_gain=0.01)
        with torch.no_grad():
            self.actor[-1].bias.fill_(math.log(cfg.init_rate / (1 - cfg.init_rate)))
        self.critic = mlp(self.state_dim, 64, 2, 1, out_gain=1.0)
        self.optimizer = torch.optim.Adam(list(self.actor.parameters()) + list(self.critic.parameters()), lr=cfg.lr,
                                          eps=1e-5)
        self.explore_fraction = cfg.explore_start
        self._rollout: Optional[PPORollout] = None

    # ------------------------------------------------------------------ state and policy
    def bins(self, rays: RayBundle, jitter: bool) -> RayBins:
        """The rays' candidate intervals, with the grid's bits and opacities at their midpoints."""
        starts, ends = uniform_bins(rays, self.cfg.n_bins, jitter)
        valid = ends > starts
        if self.uses_grid:
            occupied, grid_alpha = self.grid.along(rays, starts, ends)
        else:
            occupied, grid_alpha = valid, torch.zeros_like(starts)
        return RayBins(starts, ends, valid, occupied, grid_alpha)

    def states(self, rays: RayBundle, occupied: torch.Tensor, grid_alpha: torch.Tensor) -> torch.Tensor:
        """Policy input (R, D): Fourier(origin, L=10), Fourier(direction, L=4)[, grid bits or alphas]."""
        centre = 0.5 * (self.aabb[0] + self.aabb[1])
        half = 0.5 * (self.aabb[1] - self.aabb[0]).max()
        parts = [frequency_encode((rays.origins - centre) / half, self.cfg.pos_freqs),
                 frequency_encode(rays.directions, self.cfg.dir_freqs)]
        if self.cfg.occupancy_state == "bits":
            parts.append(occupied.float())
        elif self.cfg.occupancy_state == "alpha":
            parts.append(grid_alpha.clamp(0.0, 1.0))
        return torch.cat(parts, -1)

    def logits(self, states: torch.Tensor) -> torch.Tensor:
        return self.actor(states)  # (R, K)

    def value(self, states: torch.Tensor) -> torch.Tensor:
        return self.critic(states)[:, 0]  # (R,)

    def decidable(self, valid: torch.Tensor, occupied: torch.Tensor) -> torch.Tensor:
        return occupied if self.cfg.occupancy_gate else valid

    # ------------------------------------------------------------------ sampling
    @torch.no_grad()
    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        starts, ends, valid, occupied, grid_alpha = self.bins(rays, self.training)
        states = self.states(rays, occupied, grid_alpha)
        logits = self.logits(states)
        allowed = self.decidable(valid, occupied)
        if not self.training:
            keep = (torch.sigmoid(logits) > self.cfg.threshold) & allowed
            return terminate_early(pack_dense(starts, ends, keep), rays, density_fn, self.cfg.early_termination)

        bits = bernoulli_sample(logits)
        greedy = torch.sigmoid(logits) > self.cfg.threshold
        n = len(rays)
        explore = torch.rand(n, device=logits.device) < self.explore_fraction  # (R,)
        explore_keep = occupied if self.cfg.explore_sampler == "occupancy" else valid
        policy_keep = (greedy if self.cfg.field_mask == "greedy" else bits) & allowed
        keep = torch.where(explore[:, None], explore_keep, policy_keep)
        samples = pack_dense(starts, ends, keep)
        if self.cfg.explore_sampler == "occupancy":
            # Early termination on the exploration rays, exactly as the occupancy-grid sampler does.
            samples = terminate_early(samples, rays, density_fn, self.grid.cfg.early_termination, among=explore)
        m = min(n, self.cfg.rollout_rays)
        self._rollout = PPORollout(rays=rays[:m], states=states[:m], bits=bits[:m], starts=starts[:m], ends=ends[:m],
                                   allowed=allowed[:m], log_prob=bernoulli_log_prob(logits[:m], bits[:m]),
                                   policy_spr=float((bits & allowed).float().sum(1).mean()),
                                   greedy_spr=float((greedy & allowed).float().sum(1).mean()))
        return samples

    def training_state(self) -> dict:
        return {"optimizer": self.optimizer.state_dict(), "explore_fraction": float(self.explore_fraction)}

    def load_training_state(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])
        self.explore_fraction = float(state["explore_fraction"])

    # ------------------------------------------------------------------ learning
    def reward_fn(self):
        fn, c = REWARDS[self.cfg.reward], self.cfg
        return lambda mse, s: fn(mse, s, alpha=c.alpha, beta=c.beta, cost=c.cost)

    @torch.no_grad()
    def evaluate_all_bins(self, field: nn.Module, ro: PPORollout) -> tuple[torch.Tensor, torch.Tensor]:
        """Field at every decidable interval of the rollout rays: alphas (M, K), rgbs (M, K, 3)."""
        rays = ro.rays
        ray_idx, bin_idx = ro.allowed.nonzero(as_tuple=True)
        t0, t1 = ro.starts[ray_idx, bin_idx], ro.ends[ray_idx, bin_idx]
        x = points_along(rays.origins[ray_idx], rays.directions[ray_idx], 0.5 * (t0 + t1))
        alphas = torch.zeros_like(ro.starts)
        rgbs = torch.zeros(ro.starts.shape + (3,), device=alphas.device)
        if len(ray_idx) > 0:
            sigma, rgb = field(x, rays.directions, ray_indices=ray_idx)
            alphas[ray_idx, bin_idx] = 1.0 - torch.exp(-sigma * (t1 - t0))
            rgbs[ray_idx, bin_idx] = rgb
        return alphas, rgbs

    def update(self, step: int, density_fn: Optional[DensityFn] = None, field: Optional[nn.Module] = None,
               target: Optional[torch.Tensor] = None, background: Optional[torch.Tensor] = None,
               progress: float = 0.0, **kwargs) -> dict[str, float]:
        stats: dict[str, float] = {}
        if self.uses_grid:
            stats.update(self.grid.update(step, density_fn=density_fn))
        c = self.cfg
        frac = min(progress / c.explore_decay, 1.0) if c.explore_decay > 0 else 1.0
        self.explore_fraction = c.explore_start + (c.explore_end - c.explore_start) * frac
        stats["ppo/explore_fraction"] = self.explore_fraction
        ro, self._rollout = self._rollout, None
        if ro is None or field is None or target is None or step % c.update_every != 0:
            return stats
        m = ro.states.shape[0]
        bg = background[:m] if background is not None and background.dim() == 2 else (
            background.expand(m, 3) if background is not None else torch.ones(m, 3, device=target.device))
        alphas, rgbs = self.evaluate_all_bins(field, ro)
        mask = ro.bits & ro.allowed
        reward, reward_flip = flip_rewards(alphas, rgbs, mask, bg, target[:m], self.reward_fn(), c.n_bins)
        with torch.no_grad():
            values = self.value(ro.states)
        # the critic's target: the reward, or (normalize_returns) the reward standardised over the batch
        returns = (reward - reward.mean()) / (reward.std() + 1e-8) if c.ppo.normalize_returns and m > 1 else reward
        if c.advantage == "counterfactual":
            adv = reward[:, None] - reward_flip  # (R, K): how much better the taken bit is than its flip
        else:
            adv = (returns - values)[:, None].expand_as(alphas).contiguous()
        batch = Rollout(states=ro.states, bits=ro.bits, old_log_prob=ro.log_prob, valid=ro.allowed,
                        adv=adv, returns=returns, old_values=values)
        generator = None
        if collectives.active():
            # One policy over every rank: each rank scored its own rollout rays with its own field
            # evaluations; the rays are gathered and every rank takes the same update on the global
            # batch (advantages normalised over it), its minibatches drawn alike.
            batch = Rollout(*collectives.gather_rows_many([batch.states, batch.bits, batch.old_log_prob,
                                                            batch.valid, batch.adv, batch.returns,
                                                            batch.old_values]))
            generator = torch.Generator(device=batch.states.device).manual_seed(step)
        params = list(self.actor.parameters()) + list(self.critic.parameters())
        with torch.enable_grad():
            stats.update(ppo_update(self.logits, self.value, params, self.optimizer, batch, c.ppo, generator,
                                    critic_params=list(self.critic.parameters())))
        # The same update on the same data gives the same weights; the broadcast keeps it so even where
        # a reduction's order differs between ranks.
        collectives.broadcast_(params)
        stats["ppo/mean_reward"] = float(reward.mean())
        stats["ppo/samples_per_ray"] = ro.policy_spr
        stats["ppo/greedy_samples_per_ray"] = ro.greedy_spr
        stats["ppo/decidable_per_ray"] = float(ro.allowed.float().sum(1).mean())
        return stats
