"""Plain eager reference of the multi-resolution hash encoding (Mueller et al. 2022).

This file is the source of truth for the maths; the fast path (``hash_grid_fast``) must
match it exactly. It is deliberately naive: for each level and each of the 8 cell corners
it indexes the table with autograd (``table[idx]``), weights and sums. That makes autograd
build one dense table-sized gradient per (level, corner) gather, which is why it is slow.

Conventions (shared with the fast path):

- Input ``x`` is (N, 3) in [0, 1]^3 (the caller normalises by the scene box); it is clamped.
- Level ``l`` has resolution ``N_l = floor(N_min * b**l)`` with
  ``b = exp((ln N_max - ln N_min) / (L - 1))``, i.e. ``N_l`` cells and ``N_l + 1`` vertices
  per axis.
- ``pos = x * N_l``; ``corner = min(floor(pos), N_l - 1)``; ``frac = pos - corner``. So
  ``x = 1.0`` lands in the last cell with ``frac = 1`` (no out-of-range vertex).
- A level's table holds ``min(T, (N_l + 1)^3)`` rows rounded up to a multiple of 8. Where
  ``(N_l + 1)^3 <= T`` the level is dense: ``idx = x + y (N_l+1) + z (N_l+1)^2``; otherwise
  ``idx = (x * 1) ^ (y * 2654435761) ^ (z * 805459861)`` in int64, masked to ``T - 1``
  (T is a power of two, so the mask is ``mod T``).
- All levels live in ONE flat table of shape (sum of level sizes, F); ``offsets[l]`` is the
  first row of level ``l``.
- Corner ``c`` has bits ``(c & 1, c >> 1 & 1, c >> 2 & 1)`` for (x, y, z); the trilinear
  weight is the product over axes of ``frac`` (bit 1) or ``1 - frac`` (bit 0).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any

import torch

PRIMES = (1, 2654435761, 805459861)
"""Spatial hash primes of the Instant-NGP paper, for x, y, z."""


@dataclass(frozen=True)
class GridLayout:
    """Per-level geometry of a hash grid, derived from its config."""

    resolutions: tuple[int, ...]
    """N_l per level (cells per axis)."""
    sizes: tuple[int, ...]
    """Rows of each level's table (multiple of 8)."""
    offsets: tuple[int, ...]
    """First row of each level in the flat table."""
    dense: tuple[bool, ...]
    """True where the level is indexed densely (all vertices fit)."""
    hashmap_size: int
    """T = 2^log2_hashmap_size."""
    n_features: int
    """F, features per level."""

    @property
    def n_levels(self) -> int:
        return len(self.resolutions)

    @property
    def n_rows(self) -> int:
        """Rows of the flat table (sum of the level sizes)."""
        return self.offsets[-1] + self.sizes[-1]

    @property
    def n_dense(self) -> int:
        """Number of dense levels; they are always a prefix since N_l grows with l."""
        return sum(self.dense)


def compute_layout(cfg: Any) -> GridLayout:
    """Level resolutions, table sizes and offsets for a ``HashGridConfig``-like object."""
    n_levels = int(cfg.n_levels)
    n_min, n_max = float(cfg.base_resolution), float(cfg.max_resolution)
    if n_levels < 1:
        raise ValueError("n_levels must be >= 1")
    if cfg.log2_hashmap_size < 3 or cfg.log2_hashmap_size > 30:
        raise ValueError("log2_hashmap_size must be in [3, 30]")
    growth = math.exp((math.log(n_max) - math.log(n_min)) / (n_levels - 1)) if n_levels > 1 else 1.0
    hashmap_size = 1 << int(cfg.log2_hashmap_size)
    resolutions, sizes, offsets, dense = [], [], [], []
    offset = 0
    for level in range(n_levels):
        # small epsilon so that e.g. 16 * 2**(1/1) = 32 does not floor to 31 through rounding
        res = max(1, int(math.floor(n_min * growth**level + 1e-6)))
        n_vertices = (res + 1) ** 3
        size = min(hashmap_size, n_vertices)
        size = (size + 7) // 8 * 8
        resolutions.append(res)
        sizes.append(size)
        offsets.append(offset)
        dense.append(n_vertices <= hashmap_size)
        offset += size
    return GridLayout(
        resolutions=tuple(resolutions),
        sizes=tuple(sizes),
        offsets=tuple(offsets),
        dense=tuple(dense),
        hashmap_size=hashmap_size,
        n_features=int(cfg.n_features_per_level),
    )


def reference_encode(x: torch.Tensor, table: torch.Tensor, cfg: Any) -> torch.Tensor:
    """Encode ``x`` (N, 3) in [0, 1]^3 with the flat ``table`` (n_rows, F): (N, L*F).

    Works in any floating dtype (float64 for tests) and on any device; gradients flow to
    ``table`` and to ``x`` through plain autograd.
    """
    layout = compute_layout(cfg)
    if table.shape != (layout.n_rows, layout.n_features):
        raise ValueError(f"table has shape {tuple(table.shape)}, expected {(layout.n_rows, layout.n_features)}")
    x = x.to(table.dtype).clamp(0.0, 1.0)
    outputs = []
    for level in range(layout.n_levels):
        res = layout.resolutions[level]
        pos = x * res  # (N, 3)
        corner = torch.floor(pos).clamp(max=res - 1).detach()  # (N, 3)
        frac = pos - corner  # (N, 3)
        corner = corner.long()
        feat = torch.zeros(x.shape[0], layout.n_features, dtype=table.dtype, device=table.device)
        for c in range(8):
            bits = ((c >> 0) & 1, (c >> 1) & 1, (c >> 2) & 1)
            cx, cy, cz = (corner[:, a] + bits[a] for a in range(3))
            if layout.dense[level]:
                stride = res + 1
                idx = cx + cy * stride + cz * stride * stride
            else:
                idx = (cx * PRIMES[0]) ^ (cy * PRIMES[1]) ^ (cz * PRIMES[2])
                idx = idx & (layout.hashmap_size - 1)
            weight = torch.ones_like(x[:, 0])
            for a in range(3):
                weight = weight * (frac[:, a] if bits[a] else 1.0 - frac[:, a])
            feat = feat + weight[:, None] * table[layout.offsets[level] + idx]
        outputs.append(feat)
    return torch.cat(outputs, dim=-1)
