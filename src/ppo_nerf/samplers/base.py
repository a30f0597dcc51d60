"""The sampler interface every sampler implements (uniform, occupancy grid, hierarchical, PPO).

rays in -> packed samples out. A sampler keeps no training data between calls: what a learning
sampler needs after the field's step (the PPO agent's rollout) is returned by ``sample_train``
and handed back by the training loop, which also refreshes the occupancy grid and updates the
agent by name (engine/trainer.py).
"""

from __future__ import annotations

from typing import Any, Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn


class Sampler(torch.nn.Module):
    """Base class: subclasses implement ``sample``; ``sample_train`` where training needs more."""

    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        """Choose the intervals to evaluate along each ray. ``self.training`` selects jitter."""
        raise NotImplementedError

    def sample_train(self, rays: RayBundle, density_fn: Optional[DensityFn], progress: float
                     ) -> tuple[RaySamples, Optional[Any]]:
        """A training batch's samples and what the sampler's learner needs of them afterwards (the
        PPO agent's rollout; None for samplers that do not learn). ``progress`` in [0, 1] is the
        share of the training budget spent."""
        return self.sample(rays, density_fn), None


def hold(owner: torch.nn.Module, name: str, module: Optional[torch.nn.Module]) -> None:
    """Keep a reference to a module another one owns (the model's occupancy grid, its agent) without
    making it a submodule here: its weights have one home in the state dict, and moving the model
    moves it once."""
    object.__setattr__(owner, name, module)
