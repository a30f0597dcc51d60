"""The sampler interface every sampler implements (uniform, occupancy grid, hierarchical, PPO).

rays in -> packed samples out; an optional per-step ``update`` hook for samplers that learn or
keep state (the occupancy grid, the PPO policy). The trainer knows nothing else about them.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples

DensityFn = Callable[[torch.Tensor], torch.Tensor]  # positions (N, 3) -> sigma (N,)


class Sampler(torch.nn.Module):
    """Base class: subclasses implement ``sample``; ``update`` is optional."""

    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        """Choose the intervals to evaluate along each ray. ``self.training`` selects jitter."""
        raise NotImplementedError

    def update(self, step: int, density_fn: Optional[DensityFn] = None, **kwargs) -> dict[str, float]:
        """Per-training-step hook; returns scalars to log (may be empty)."""
        return {}
