"""The sampler interface every sampler implements (uniform, occupancy grid, hierarchical, PPO).

rays in -> packed samples out; an optional per-step ``update`` hook for samplers that learn or
keep state (the occupancy grid, the PPO policy). The trainer knows nothing else about them.
"""

from __future__ import annotations

from typing import Callable, Optional

import torch

from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import accumulate, exclusive_segment_cumsum, ray_offsets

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
                    among: Optional[torch.Tensor] = None, first_slice: int = 8) -> RaySamples:
    """Early ray termination (Instant-NGP; nerfacc's ``render_visibility_from_density``): drop every
    sample whose transmittance in front of it is below ``threshold``, as it could add at most that
    much to the pixel.

    The density is evaluated front to back in slices of each ray's samples (``first_slice`` of them,
    then twice as many each round), and a ray whose transmittance has fallen below ``threshold`` is
    not evaluated further: what lies behind an opaque surface (the far side of an object, the space
    behind a wall) costs no density evaluation. The samples kept are those of one pass over them all.

    ``among`` (R,) bool limits it to some rays (the PPO sampler's exploration rays); the others keep
    all their samples. ``threshold <= 0`` or no ``density_fn`` keeps everything.
    """
    if threshold <= 0 or density_fn is None or len(samples) == 0:
        return samples
    n = samples.n_rays
    sel = torch.ones(len(samples), dtype=torch.bool, device=samples.ray_indices.device) if among is None \
        else among[samples.ray_indices]  # (S,)
    if not sel.any():
        return samples
    offsets, _ = ray_offsets(samples.ray_indices, n)
    rank = torch.arange(len(samples), device=sel.device) - offsets[samples.ray_indices]  # (S,) place on its ray
    depth = torch.zeros(n, dtype=torch.float64, device=sel.device)  # optical depth of each ray so far
    alive = torch.ones(n, dtype=torch.bool, device=sel.device)
    keep = torch.ones(len(samples), dtype=torch.bool, device=sel.device)
    evaluated = ~sel
    lo, width = 0, first_slice
    while True:
        part = sel & (rank >= lo) & (rank < lo + width) & alive[samples.ray_indices]
        idx = part.nonzero(as_tuple=True)[0]
        if len(idx) == 0:
            break
        sub = samples.select(part)
        sigma_delta = (density_fn(sub.positions(rays)) * (sub.t_ends - sub.t_starts)).double()
        before = depth[sub.ray_indices] + exclusive_segment_cumsum(sigma_delta, sub.ray_indices, n)
        keep[idx[torch.exp(-before) < threshold]] = False
        depth = depth + accumulate(sigma_delta, sub.ray_indices, n)
        alive = torch.exp(-depth) >= threshold
        evaluated[idx] = True
        lo, width = lo + width, 2 * width
    keep &= evaluated  # the rest lies behind a ray's termination
    return samples.select(keep)
