"""The sampler interface every sampler implements (uniform, occupancy grid, hierarchical, PPO).

rays in -> packed samples out; an optional per-step ``update`` hook for samplers that learn or
keep state (the occupancy grid, the PPO policy). The trainer knows nothing else about them.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import render_weights

DensityFn = Callable[[torch.Tensor], torch.Tensor]  # positions (N, 3) -> sigma (N,)


class Sampler(torch.nn.Module):
    """Base class: subclasses implement ``sample``; ``update`` is optional."""

    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        """Choose the intervals to evaluate along each ray. ``self.training`` selects jitter."""
        raise NotImplementedError

    def update(self, step: int, density_fn: Optional[DensityFn] = None, **kwargs) -> dict[str, float]:
        """Per-training-step hook; returns scalars to log (may be empty)."""
        return {}

    def training_state(self) -> dict:
        """What resuming needs beyond the state dict (a learning sampler's optimiser, schedules):
        tensors and plain types only."""
        return {}

    def load_training_state(self, state: dict) -> None:
        """Restores what ``training_state`` returned."""


def terminate_early(samples: RaySamples, rays: RayBundle, density_fn: Optional[DensityFn], threshold: float,
                    among: Optional[torch.Tensor] = None) -> RaySamples:
    """Early ray termination (Instant-NGP; nerfacc's ``render_visibility_from_density``): drop every
    sample whose transmittance in front of it is below ``threshold``, as it could add at most that
    much to the pixel.

    ``among`` (R,) bool limits it to some rays (the PPO sampler's exploration rays); the others keep
    all their samples. ``threshold <= 0`` or no ``density_fn`` keeps everything.
    """
    if threshold <= 0 or density_fn is None or len(samples) == 0:
        return samples
    if among is None:
        _, trans, _ = render_weights(samples, density_fn(samples.positions(rays)))
        return samples.select(trans >= threshold)
    sel = among[samples.ray_indices]  # (S,)
    if not sel.any():
        return samples
    sub = samples.select(sel)
    _, trans, _ = render_weights(sub, density_fn(sub.positions(rays)))
    keep = torch.ones(len(samples), dtype=torch.bool, device=sel.device)
    keep[sel.nonzero(as_tuple=True)[0][trans < threshold]] = False
    return samples.select(keep)
