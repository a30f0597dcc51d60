"""The PPO agent of PPO-NeRF (paper Sec. 3.2-3.3): the actor and critic, their Adam, and the update
from a training batch's rollout.

The agent keeps no training data between calls: ``PPOSampler.sample_train`` returns the rollout
with the batch's samples, and the training loop hands it to ``PPOAgent.update`` after the field's
optimiser step, with the field, the batch's target colours and its backgrounds.

The update (module docstring of samplers/ppo.py for the loop around it):
1. for the rollout's rays the field is evaluated once at every decidable interval without
   gradient, so the reward of the sampled mask and of each single-bit flip is a cheap re-composite
   (rl/counterfactual.py); the reward combines that MSE with the sampling ratio (Eq. 1, or the
   additive alternative);
2. PPO (per-bit clipping, entropy per bit) updates the actor and critic on those rays.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import nn

from ppo_nerf import collectives
from ppo_nerf.adam import adam
from ppo_nerf.encodings.frequency import frequency_encode
from ppo_nerf.fields.fused_mlp import fused_mlp
from ppo_nerf.mlp import mlp
from ppo_nerf.rays import RayBundle, points_along
from ppo_nerf.rendering import alpha_from_density
from ppo_nerf.rl.counterfactual import flip_rewards
from ppo_nerf.rl.ppo import Rollout, ppo_update
from ppo_nerf.rl.rewards import REWARDS
from ppo_nerf.samplers.ppo_config import PPOSamplerConfig
from ppo_nerf.space import SceneSpace


@dataclass
class PPORollout:
    """What ``PPOSampler.sample_train`` returns of a training batch for the agent's update: the first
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
    policy_spr: torch.Tensor
    """() mean sampled intervals per ray of the stochastic action, over the whole batch."""
    greedy_spr: torch.Tensor
    """() mean sampled intervals per ray of the greedy mask, over the whole batch."""
    explore_fraction: float
    """The share of the batch's rays that were exploration rays (logged)."""


class PPOAgent(nn.Module):
    """A policy (actor) that reads a ray's state and outputs one Bernoulli logit per interval, a critic
    for its value, and their own Adam (the field's optimiser never sees them)."""

    def __init__(self, cfg: PPOSamplerConfig, space: SceneSpace):
        super().__init__()
        self.cfg = cfg
        self.space = space  # the model's (models.Model): the state's origin is in units of its box
        self.state_dim = (3 * (1 + 2 * cfg.pos_freqs) + 3 * (1 + 2 * cfg.dir_freqs)
                          + (cfg.n_bins if cfg.occupancy_state != "none" else 0))
        # CleanRL's initialisation, a small actor head: the start is near the bias (init_rate everywhere).
        self.actor = mlp(self.state_dim, cfg.hidden_dim, cfg.hidden_layers, cfg.n_bins, out_gain=0.01)
        with torch.no_grad():
            self.actor[-1].bias.fill_(math.log(cfg.init_rate / (1 - cfg.init_rate)))
        self.critic = mlp(self.state_dim, 64, 2, 1, out_gain=1.0)
        # fused where torch has it: its step skips a non-finite minibatch without a host sync (rl/ppo.py)
        self.optimizer = adam(list(self.actor.parameters()) + list(self.critic.parameters()),
                              lr=cfg.lr, betas=(0.9, 0.999), eps=1e-5)

    def states(self, rays: RayBundle, occupied: torch.Tensor, grid_alpha: torch.Tensor) -> torch.Tensor:
        """Policy input (R, D): Fourier(origin, L=10), Fourier(direction, L=4)[, grid bits or alphas]."""
        parts = [frequency_encode(self.space.normalize(rays.origins), self.cfg.pos_freqs),
                 frequency_encode(rays.directions, self.cfg.dir_freqs)]
        if self.cfg.occupancy_state == "bits":
            parts.append(occupied.float())
        elif self.cfg.occupancy_state == "alpha":
            parts.append(grid_alpha.clamp(0.0, 1.0))
        return torch.cat(parts, -1)

    # Through the field's fused MLP node (fields/fused_mlp.py, the nn.Sequential its reference): one
    # autograd node per network, about half the kernels of a PPO minibatch's forward and backward.
    def logits(self, states: torch.Tensor) -> torch.Tensor:
        return fused_mlp(self.actor, states)  # (R, K)

    def value(self, states: torch.Tensor) -> torch.Tensor:
        return fused_mlp(self.critic, states)[:, 0]  # (R,)

    def training_state(self) -> dict:
        """What resuming needs beyond the state dict: the agent's Adam."""
        return {"optimizer": self.optimizer.state_dict()}

    def load_training_state(self, state: dict) -> None:
        self.optimizer.load_state_dict(state["optimizer"])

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
            sigma, rgb = field(x, rays.directions, ray_indices=ray_idx, camera_indices=rays.camera_indices)
            alphas[ray_idx, bin_idx] = alpha_from_density(sigma, t1 - t0)
            rgbs[ray_idx, bin_idx] = rgb
        return alphas, rgbs

    def update(self, rollout: PPORollout, field: nn.Module, target: torch.Tensor, background: torch.Tensor,
               step: int) -> dict[str, torch.Tensor | float]:
        """One PPO update on ``rollout`` every ``update_every`` steps (else nothing).

        target, background: (R, 3) of the whole training batch; the rollout's rays are its first M.
        Returns the diagnostics to log (the rollout's share of exploration rays at every step)."""
        c = self.cfg
        if step % c.update_every != 0:
            return {"ppo/explore_fraction": rollout.explore_fraction}
        ro, m = rollout, rollout.states.shape[0]
        alphas, rgbs = self.evaluate_all_bins(field, ro)
        reward, reward_flip = flip_rewards(alphas, rgbs, ro.bits & ro.allowed, background[:m], target[:m],
                                           self.reward_fn(), c.n_bins)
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
            stats = ppo_update(self.logits, self.value, params, self.optimizer, batch, c.ppo, generator,
                               critic_params=list(self.critic.parameters()))
        # The same update on the same data gives the same weights; the broadcast keeps it so even where
        # a reduction's order differs between ranks.
        collectives.broadcast_(params)
        # tensors: the training loop reads them with its log line, not here
        stats["ppo/mean_reward"] = reward.mean()
        stats["ppo/samples_per_ray"] = ro.policy_spr
        stats["ppo/greedy_samples_per_ray"] = ro.greedy_spr
        stats["ppo/explore_fraction"] = ro.explore_fraction
        stats["ppo/decidable_per_ray"] = ro.allowed.float().sum(1).mean()
        return stats
