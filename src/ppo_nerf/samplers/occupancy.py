"""Instant-NGP occupancy grid sampling (Mueller et al. 2022, Sec. 4; nerfacc's OccGridEstimator).

``OccupancyGrid`` is the estimator: a 128^3 grid over the scene box (over all of space contracted,
in an unbounded scene) holding an EMA of each cell's opacity, refreshed from the field's density
by the training loop (``update``). The model owns it; the samplers that read it (this one, the PPO
agent's, the transmittance rule) hold a reference. With ``cull_unseen`` (``train --cull-unseen``), the
cells that no training camera sees stay empty (``mark_unseen``, samplers/visibility.py).

``OccupancyGridSampler`` is Instant-NGP's sampler over it: uniform intervals whose midpoints fall
in empty cells are skipped, and a ray stops once its transmittance drops below 1e-4 (early ray
termination).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Optional

import torch

from torch import nn

from ppo_nerf import collectives
from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.rendering import DensityFn, alpha_from_density, terminate_early_packed
from ppo_nerf.samplers.base import Sampler, hold
from ppo_nerf.samplers.occupancy_march import march
from ppo_nerf.space import SceneSpace


@dataclass
class OccupancyGridConfig:
    """The occupancy grid (Instant-NGP / nerfacc defaults): resolution, EMA, threshold, refresh, early termination."""

    resolution: int = 128
    """Cells per side of the grid over the scene box."""
    n_bins: int = 192
    """Uniform candidate intervals per ray before the grid's culling."""
    ema_decay: float = 0.95
    """Each update multiplies every cell's opacity by this before taking the max with new samples."""
    threshold: float = 0.01
    """A cell is occupied where its opacity exceeds min(threshold, mean opacity)."""
    update_every: int = 16
    """Training steps between grid updates."""
    warmup_steps: int = 256
    """Before this step every cell is re-evaluated at each update; afterwards a quarter at random
    and a quarter of the occupied ones, as in Instant-NGP."""
    early_termination: float = 1e-4
    """Drop samples once the transmittance in front of them falls below this (0 disables)."""
    chunk: int = 1 << 18
    """Points per density evaluation when updating the grid (bounds memory)."""
    cull_unseen: bool = False
    """Mark the cells that no training camera sees empty for the whole run (instant-ngp's and
    nerfacc's ``mark_invisible_cells``): no training ray supervises them, so whatever density the hash
    grid's collisions leave there would show as floaters in views from elsewhere (samplers/visibility.py)."""


def cell_ijk(idx: torch.Tensor, resolution: int) -> torch.Tensor:
    """The inverse of ``OccupancyGrid.cell_index``: flat cell indices (N,) -> their (i, j, k) (N, 3)
    as floats, i along x."""
    r = resolution
    return torch.stack([idx // (r * r), (idx // r) % r, idx % r], -1).float()


class OccupancyGrid(nn.Module):
    """A ``resolution``^3 EMA of opacity over the model's space (``space.to_unit``'s cube), and the
    binary occupancy read from it. Everything starts occupied, so that the first steps see the whole
    box."""

    def __init__(self, cfg: OccupancyGridConfig, space: SceneSpace):
        super().__init__()
        self.cfg = cfg
        self.space = space  # the model's (models.Model), not a copy
        # Typical interval length in the box: its diagonal over the number of bins.
        self.step_size = space.diagonal / cfg.n_bins
        r = cfg.resolution
        self.register_buffer("occs", torch.zeros(r ** 3))  # (r^3,) EMA of opacity per cell
        self.register_buffer("binary", torch.ones(r ** 3, dtype=torch.bool))
        # The cells that may be occupied (``mark_unseen``): not saved, as the training cameras decide it
        # and the trainer marks it again on resume; ``binary`` (saved) has it applied already.
        self.register_buffer("seen", torch.ones(r ** 3, dtype=torch.bool), persistent=False)

    def mark_unseen(self, seen: torch.Tensor) -> None:
        """Keep the cells where ``seen`` (r^3,) bool is False empty from now on (visibility.cells_seen)."""
        self.seen.copy_(seen)
        self.binary &= self.seen

    def cell_index(self, x: torch.Tensor) -> torch.Tensor:
        """Flat cell index of world points (N, 3) -> (N,) long; points outside are clamped."""
        r = self.cfg.resolution
        ijk = (self.space.to_unit(x) * r).long().clamp(0, r - 1)
        return (ijk[:, 0] * r + ijk[:, 1]) * r + ijk[:, 2]

    def occupied(self, x: torch.Tensor) -> torch.Tensor:
        return self.binary[self.cell_index(x)]

    def along(self, rays: RayBundle, starts: torch.Tensor, ends: torch.Tensor,
              with_alpha: bool = True) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
        """The grid at the midpoints of dense intervals (R, K): occupied (bool, and only where the
        interval has positive length) and, ``with_alpha``, the cell's EMA opacity (0 where it has none;
        else None). The occupancy sampler does without: the opacity's gather of 192 cells a ray was most
        of the 99 -> 68 ms of the sampler's own time per lego step (docs/benchmarks.md, step profile)."""
        valid = ends > starts
        cells = self.cell_index(rays.midpoints(starts, ends).reshape(-1, 3))
        occupied = self.binary[cells].view_as(starts) & valid
        if not with_alpha:
            return occupied, None
        alpha = torch.where(valid, self.occs[cells].view_as(starts), torch.zeros_like(starts))
        return occupied, alpha

    def _cell_centres_jittered(self, idx: torch.Tensor) -> torch.Tensor:
        ijk = cell_ijk(idx, self.cfg.resolution)
        u = (ijk + torch.rand_like(ijk)) / self.cfg.resolution
        return self.space.from_unit(u)

    @torch.no_grad()
    def refresh(self, density_fn: DensityFn, all_cells: bool) -> None:
        """One EMA update of the grid from fresh density samples.

        Under data-parallel training each rank evaluates its share of the cells and a max over the
        ranks merges them: a cell's EMA is max(decay * old, new) wherever it was evaluated and
        decay * old elsewhere, so the merged grid is the single-process update of all the cells,
        identical on every rank, at 1/N of the density evaluations each."""
        n = self.cfg.resolution ** 3
        dev = self.occs.device
        if all_cells:
            idx = collectives.my_share(torch.arange(n, device=dev))
        else:
            draw = n // 4 // collectives.world_size()
            uniform = torch.randint(0, n, (draw,), device=dev)
            occupied = self.binary.nonzero(as_tuple=True)[0]
            if len(occupied) > 0:
                occupied = occupied[torch.randint(0, len(occupied), (draw,), device=dev)]
            idx = torch.cat([uniform, occupied])
        new = torch.empty(len(idx), device=dev)
        for i in range(0, len(idx), self.cfg.chunk):
            x = self._cell_centres_jittered(idx[i:i + self.cfg.chunk])
            # beyond an unbounded scene's box the intervals, like the cells, grow with the distance
            new[i:i + self.cfg.chunk] = alpha_from_density(density_fn(x), self.step_size * self.space.stretch(x))
        self.occs.mul_(self.cfg.ema_decay)
        self.occs.scatter_reduce_(0, idx, new, reduce="amax")
        collectives.all_reduce_(self.occs, "max")
        if self.cfg.cull_unseen:  # the mean over the cells that may be occupied, as tensors: no host sync
            mean = (self.occs * self.seen).sum() / self.seen.sum().clamp_min(1)
            self.binary.copy_((self.occs > mean.clamp(max=self.cfg.threshold)) & self.seen)
        else:
            self.binary.copy_(self.occs > self.occs.mean().clamp(max=self.cfg.threshold))

    def update(self, step: int, density_fn: DensityFn) -> dict[str, torch.Tensor]:
        """The training loop's call after each optimiser step: a refresh every ``update_every`` steps
        (every cell during the warm-up); returns what to log, as tensors (the loop reads them once
        per log line)."""
        if step % self.cfg.update_every != 0:
            return {}
        self.refresh(density_fn, all_cells=step < self.cfg.warmup_steps)
        return {"sampler/occupied_fraction": self.binary.float().mean()}


@torch.no_grad()
def distill_grid(density_fn: DensityFn, space: SceneSpace, cfg: Optional[OccupancyGridConfig] = None,
                 passes: int = 4) -> OccupancyGrid:
    """An occupancy grid of a trained field that had none (a proposal sampler's): every cell refreshed
    ``passes`` times at fresh jittered points, so a thin surface anywhere in a cell is caught (the
    EMA's max over the passes); on the device of ``space``'s box."""
    grid = OccupancyGrid(cfg or OccupancyGridConfig(), space).to(space.aabb.device)
    for _ in range(passes):
        grid.refresh(density_fn, all_cells=True)
    return grid


class OccupancyGridSampler(Sampler):
    """Instant-NGP's sampler: 192 uniform intervals per ray, minus those in empty grid cells, minus
    those behind an opaque surface (early termination). The grid is the model's (``OccupancyGrid``).
    """

    def __init__(self, cfg: OccupancyGridConfig, grid: OccupancyGrid):
        super().__init__()
        self.cfg = cfg
        hold(self, "grid", grid)

    @torch.no_grad()
    def sample(self, rays: RayBundle, density_fn: Optional[DensityFn] = None) -> RaySamples:
        candidates = march(rays, self.cfg.n_bins, self.training, self.grid)
        if self.cfg.early_termination <= 0 or density_fn is None:
            return candidates
        return candidates.select(terminate_early_packed(rays, candidates, density_fn, self.cfg.early_termination,
                                                        self.cfg.n_bins))
