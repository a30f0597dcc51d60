"""Multi-resolution hash encoding (Instant-NGP, Mueller et al. 2022), as a torch module.

``HashGridEncoding(cfg)(x)`` maps points ``x`` (N, 3) in [0, 1]^3 to (N, L*F) features.
The table is ONE flat ``nn.Parameter`` (sum of level sizes, F) so the trainer can put it in
one Adam param group with eps 1e-15. Conventions (scaling, hashing, corner order) are
documented in ``hash_grid_reference``; backends in ``hash_grid_fast``.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass
from typing import Literal

import torch

from ppo_nerf.choices import Choices

from . import hash_grid_fast
from .hash_grid_reference import GridLayout, compute_layout, reference_encode

logger = logging.getLogger(__name__)

Backend = Literal["auto", "cpp", "torch", "reference"]
"""``HashGridConfig.backend``'s choices."""


@dataclass
class HashGridConfig(Choices):
    """Hyperparameters of the hash grid (paper defaults)."""

    n_levels: int = 16
    """L: number of resolution levels."""
    n_features_per_level: int = 2
    """F: feature dimensions stored per table entry."""
    log2_hashmap_size: int = 19
    """log2 of T, the maximum number of entries per level (smaller is much faster on CPU)."""
    base_resolution: int = 16
    """N_min: resolution (cells per axis) of the coarsest level."""
    max_resolution: int = 2048
    """N_max: resolution of the finest level; the caller sets it from the scene."""
    init_scale: float = 1e-4
    """Table entries are initialised uniformly in [-init_scale, init_scale]."""
    backend: Backend = "auto"
    """"auto" (C++ on CPU where it builds, else torch), "cpp", "torch" or "reference"."""


class HashGridEncoding(torch.nn.Module):
    """Instant-NGP hash encoding: x (N, 3) in [0, 1]^3 -> (N, L*F) float32."""

    def __init__(self, cfg: HashGridConfig):
        super().__init__()
        self.cfg = cfg
        self.layout: GridLayout = compute_layout(cfg)
        self.out_dim: int = self.layout.n_levels * self.layout.n_features
        table = torch.empty(self.layout.n_rows, self.layout.n_features, dtype=torch.float32)
        table.uniform_(-cfg.init_scale, cfg.init_scale)
        self.params = torch.nn.Parameter(table)
        self._layout_tensors: dict[torch.device, hash_grid_fast.LayoutTensors] = {}
        self._warned = False
        # The C++ extension is built by the first CPU forward that wants it (backend_for), never
        # here: a CUDA run, on every rank, would otherwise wait 30-90 s for a build it never uses.

    def backend_for(self, device: torch.device) -> str:
        """The backend forward() uses for inputs on ``device`` (on the CPU, the first call builds
        the C++ extension; on any other device nothing is built)."""
        if self.cfg.backend == "reference":
            return "reference"
        if self.cfg.backend not in ("auto", "cpp") or device.type != "cpu":
            return "torch"
        if hash_grid_fast.load_extension() is not None:
            return "cpp"
        if self.cfg.backend == "cpp" and not self._warned:
            self._warned = True
            logger.warning("hash grid: backend 'cpp' requested but unavailable (%s); using 'torch'",
                           hash_grid_fast.extension_error())
        return "torch"

    def _lt(self, device: torch.device) -> hash_grid_fast.LayoutTensors:
        if device not in self._layout_tensors:
            self._layout_tensors[device] = hash_grid_fast.LayoutTensors(self.layout, device)
        return self._layout_tensors[device]

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (N, 3) in [0, 1]^3 (clamped) -> features (N, L*F)."""
        if x.dim() != 2 or x.shape[-1] != 3:
            raise ValueError(f"x must be (N, 3), got {tuple(x.shape)}")
        backend = self.backend_for(self.params.device)
        if backend == "reference":
            return reference_encode(x, self.params, self.cfg)
        return hash_grid_fast.fast_encode(x, self.params, self._lt(self.params.device), backend)

    def extra_repr(self) -> str:
        lay = self.layout
        return (
            f"levels={lay.n_levels}, features={lay.n_features}, T=2^{self.cfg.log2_hashmap_size}, "
            f"res={lay.resolutions[0]}..{lay.resolutions[-1]}, dense_levels={lay.n_dense}, rows={lay.n_rows}"
        )
