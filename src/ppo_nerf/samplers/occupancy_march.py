"""The occupancy grid's walk of a ray batch: each ray's ``n_bins`` uniform intervals whose midpoints
fall in occupied cells, packed (``RaySamples``, with each sample's bin in extras['bin_index']).

Two implementations, held equal bit for bit by the tests:

- ``march_reference`` (any device, bounded or unbounded): the dense (R, K) candidates of
  ``uniform_bins``, the grid read at their midpoints (``OccupancyGrid.along``), ``pack_dense``;
- the C++ walk (``csrc/occupancy_march.cpp``; CPU, float32, bounded scenes): the same intervals and
  cells computed ray by ray, nothing (R, K)-sized but one byte per candidate. On a lego step the
  dense candidates are ~1 M midpoints, cell indices and masks, to keep ~5 % of them (10 of a ray's
  192 on a trained lego field, benchmarks/occupancy_walk.py).

``march`` takes the C++ walk where it applies and the extension builds (``ppo_nerf.native``), the
reference elsewhere; both draw the same jitter (``bin_shift``), so a seed gives the same samples.
"""

from __future__ import annotations

import os

import torch

from ppo_nerf import native
from ppo_nerf.rays import RayBundle, RaySamples
from ppo_nerf.samplers.bins import bin_shift, pack_dense, uniform_bins

EXTENSION = native.Extension("occupancy_march", os.path.join(os.path.dirname(__file__), "csrc", "occupancy_march.cpp"),
                             ("-ffp-contract=off",))
"""The C++ walk, built by the first CPU march that wants it. ``-ffp-contract=off`` keeps torch's
rounding (no fused multiply-adds), which is what makes the two walks equal bit for bit."""


def march_reference(rays: RayBundle, n_bins: int, shift: torch.Tensor, grid) -> RaySamples:
    """The walk in torch ops: ``uniform_bins`` shifted by ``shift`` (R,), the cells of ``grid``
    (an ``OccupancyGrid``) at their midpoints, the occupied intervals packed."""
    starts, ends = uniform_bins(rays, n_bins, False, shift=shift)
    keep, _ = grid.along(rays, starts, ends, with_alpha=False)
    return pack_dense(starts, ends, keep)


def fast_path_applies(rays: RayBundle) -> bool:
    """Whether the C++ walk can take these rays: bounded, float32, on the CPU, the extension built."""
    return (not rays.unbounded and rays.origins.device.type == "cpu" and rays.origins.dtype == torch.float32
            and EXTENSION.load() is not None)


def march(rays: RayBundle, n_bins: int, jitter: bool, grid) -> RaySamples:
    """The occupied intervals of every ray, packed: the C++ walk where it applies, else the reference."""
    shift = bin_shift(rays, jitter)
    if not fast_path_applies(rays):
        return march_reference(rays, n_bins, shift, grid)
    ray_idx, bin_idx, t0, t1 = EXTENSION.module.march(
        rays.origins, rays.directions, rays.near, rays.far, shift, grid.binary, grid.space.aabb,
        grid.cfg.resolution, n_bins)
    return RaySamples(ray_idx, t0, t1, len(rays), extras={"bin_index": bin_idx})
