"""Instant-NGP field: hash encoding -> density MLP; SH(direction) + geometry features -> colour MLP."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch
from torch import nn

from ppo_nerf.encodings.hash_grid import HashGridConfig, HashGridEncoding
from ppo_nerf.encodings.spherical_harmonics import sh_encode
from ppo_nerf.fields.activations import trunc_exp
from ppo_nerf.fields.fused_mlp import fused_mlp, reference_mlp
from ppo_nerf.fields.precision import check_precision, compute_dtype
from ppo_nerf.mlp import mlp
from ppo_nerf.space import SceneSpace


@dataclass
class NGPFieldConfig:
    """The Instant-NGP field: its hash encoding and the widths of its two tiny MLPs."""

    grid: HashGridConfig = field(default_factory=HashGridConfig)
    """The multi-resolution hash encoding (L, F, T, N_min, N_max)."""
    hidden_dim: int = 64
    """Width of the density MLP's single hidden layer and of the colour MLP's two."""
    geo_feat_dim: int = 15
    """Features passed from the density MLP to the colour MLP besides density."""
    sh_degree: int = 4
    """Spherical-harmonics degree of the direction encoding (degree 4 = 16 coefficients)."""
    density_bias: float = -1.0
    """Added to the density pre-activation before exp, so a fresh field starts nearly empty."""
    precision: str = "auto"
    """The MLPs' compute precision: "fp32", "bf16" (fp32 master weights; rendering stays fp32) or
    "auto", which training resolves once to bf16 on a CPU with bf16 units, else fp32, and saves
    (fields/precision.py). A field built from an unresolved "auto" runs fp32."""
    mlp_backend: str = "auto"
    """"fused" (one autograd node per MLP, fields/fused_mlp.py), "torch" (nn.Sequential under
    autocast, the reference) or "auto": fused on the CPU, torch elsewhere."""


MLP_BACKENDS = ("auto", "fused", "torch")


class NGPField(nn.Module):
    """Instant-NGP's field (Mueller et al. 2022): the multi-resolution hash encoding of a point in
    the scene box, a one-hidden-layer MLP to density (truncated exp) and 15 geometry features, and
    a two-hidden-layer MLP from those and the view direction's spherical harmonics to colour."""

    def __init__(self, cfg: NGPFieldConfig, space: SceneSpace):
        super().__init__()
        self.cfg = cfg
        self.space = space  # the model's (models.Model): the box, or all of space contracted
        self.encoding = HashGridEncoding(cfg.grid)
        self.density_mlp = mlp(self.encoding.out_dim, cfg.hidden_dim, 1, 1 + cfg.geo_feat_dim)
        self.color_mlp = mlp(cfg.sh_degree ** 2 + cfg.geo_feat_dim, cfg.hidden_dim, 2, 3)
        self.dtype = compute_dtype(check_precision(cfg.precision))
        if cfg.mlp_backend not in MLP_BACKENDS:
            raise ValueError(f"mlp_backend must be one of {MLP_BACKENDS}, got {cfg.mlp_backend!r}")

    def _mlp(self, net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """net(x) in the field's precision (the result in that dtype)."""
        fused = self.cfg.mlp_backend == "fused" or (self.cfg.mlp_backend == "auto" and x.device.type == "cpu")
        return (fused_mlp if fused else reference_mlp)(net, x, self.dtype)

    def grid_parameters(self):
        return list(self.encoding.parameters())

    def mlp_parameters(self):
        return list(self.density_mlp.parameters()) + list(self.color_mlp.parameters())

    def _geometry(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = self.space.to_unit(x)  # (N, 3) in [0,1]^3: the box, or all of space contracted
        h = self._mlp(self.density_mlp, self.encoding(u))  # (N, 1 + geo), in the compute dtype
        sigma = trunc_exp(h[:, 0].float() + self.cfg.density_bias)
        return sigma, h[:, 1:]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Density at world points (N, 3) -> (N,)."""
        return self._geometry(x)[0]

    def forward(self, x: torch.Tensor, d: torch.Tensor, ray_indices: Optional[torch.Tensor] = None
                ) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (N, 3) world points, d: (N, 3) unit directions -> sigma (N,), rgb (N, 3).

        With ``ray_indices`` (N,), d holds one direction per ray (R, 3): the SH encoding is then
        computed once per ray instead of once per sample.
        """
        sigma, geo = self._geometry(x)
        sh = sh_encode(d, self.cfg.sh_degree)
        if ray_indices is not None:
            sh = sh[ray_indices]
        rgb = torch.sigmoid(self._mlp(self.color_mlp, torch.cat([sh.to(geo.dtype), geo], -1)).float())
        return sigma, rgb


def max_resolution_from_scene(aabb: torch.Tensor, focal: float, camera_distance: float,
                              lo: int = 64, hi: int = 4096, unbounded: bool = False) -> int:
    """N_max where the finest level's cell is half a pixel's footprint at the scene centre (Nyquist).

    Contracted, the box fills the middle half of the grid's cube, so the grid must be twice as fine."""
    side = float((aabb[1] - aabb[0]).max()) * (2.0 if unbounded else 1.0)
    footprint = camera_distance / max(focal, 1e-6)  # world units per pixel at the centre
    return int(min(max(2.0 * side / footprint, lo), hi))
