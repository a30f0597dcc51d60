"""Settings of the PPO sampling agent: its state, action, networks, reward, advantages,
exploration and update (docs/ppo.md says which are the paper's and which are this project's)."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

from ppo_nerf.choices import Choices
from ppo_nerf.rl.ppo import PPOConfig
from ppo_nerf.rl.rewards import Reward
from ppo_nerf.samplers.occupancy import OccupancyGridConfig


@dataclass
class PPOSamplerConfig(Choices):
    """The PPO sampling agent: its state, action, networks, reward, advantages, exploration and update
    (docs/ppo.md says which settings are the paper's and which are this project's)."""

    n_bins: int = 192
    """Uniform candidate intervals per ray (the action has one bit each)."""
    pos_freqs: int = 10
    """Fourier-feature frequencies L of the ray origin (Table 1: 10)."""
    dir_freqs: int = 4
    """Fourier-feature frequencies L of the ray direction (Table 1: 4)."""
    occupancy_state: Literal["none", "bits", "alpha"] = "alpha"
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
    reward: Reward = "additive"
    """"paper" (Eq. 1, rounding included) or "additive" (-alpha*MSE - cost*S, no rounding)."""
    alpha: float = 1000.0
    """Rendering-fidelity weight alpha (Table 1: 1000)."""
    beta: float = 10.0
    """Sampling-efficiency weight beta of the paper's reward (Table 1: 10)."""
    cost: float = 3.0
    """Cost per unit sampling ratio of the additive reward: each sampled interval costs cost/192
    (docs/ppo.md: 3 beat 5 and 10 on lego)."""
    advantage: Literal["counterfactual", "ray"] = "counterfactual"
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
    explore_sampler: Literal["occupancy", "uniform"] = "occupancy"
    """Policy-independent sampler of the exploration rays: "occupancy" or "uniform"."""
    field_mask: Literal["greedy", "sampled"] = "greedy"
    """Which mask the field trains on for policy rays: "greedy" (probability > threshold, what
    inference renders) or "sampled" (the stochastic action itself, as in the paper's loop). The
    PPO reward always scores the sampled action, from the rollout's full evaluation."""
    early_termination: float = 0.0
    """Drop the policy's intervals behind transmittance below this, at inference and on the policy's
    training rays alike (0: the mask alone decides; the PPO reward always scores the mask itself)."""
    ppo: PPOConfig = field(default_factory=PPOConfig)
    """The PPO update."""
    occupancy: OccupancyGridConfig = field(default_factory=OccupancyGridConfig)
    """The grid used for gating, the extended state and exploration rays."""

    @property
    def uses_grid(self) -> bool:
        """Whether the agent reads the occupancy grid (its state, its gate or its exploration rays):
        only then does the model keep one and the training loop refresh it."""
        return self.occupancy_state != "none" or self.occupancy_gate or self.explore_sampler == "occupancy"
