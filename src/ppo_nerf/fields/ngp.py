"""Instant-NGP field: hash encoding -> density MLP; SH(direction) + geometry features -> colour MLP."""

from __future__ import annotations

import copy
from dataclasses import dataclass, field
from typing import Literal, Optional

import torch
from torch import nn

from ppo_nerf.choices import Choices
from ppo_nerf.encodings.hash_grid import HashGridConfig, HashGridEncoding
from ppo_nerf.encodings.spherical_harmonics import sh_encode
from ppo_nerf.fields.activations import trunc_exp
from ppo_nerf.fields.fused_mlp import cpp_runs, fused_mlp, linear_layers, reference_mlp
from ppo_nerf.fields.precision import Precision, compute_dtype
from ppo_nerf.mlp import mlp
from ppo_nerf.space import SceneSpace


MlpBackend = Literal["auto", "cpp", "fused", "torch"]
"""``NGPFieldConfig.mlp_backend``'s choices."""

ColorBasis = Literal["rgb", "opponent"]
"""``NGPFieldConfig.color_basis``'s choices."""


@dataclass
class NGPFieldConfig(Choices):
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
    precision: Precision = "auto"
    """The MLPs' compute precision: "fp32", "bf16" (fp32 master weights; rendering stays fp32) or
    "auto", which training resolves once to bf16 on a CPU with bf16 units, else fp32, and saves
    (fields/precision.py). A field built from an unresolved "auto" runs fp32."""
    mlp_backend: MlpBackend = "auto"
    """"cpp" (the tiled C++ kernel, fp32 on the CPU: fields/csrc/mlp.cpp), "fused" (oneDNN's
    linear per layer in one autograd node, fields/fused_mlp.py), "torch" (nn.Sequential under
    autocast, the reference) or "auto": on the CPU cpp for fp32 where it builds and fused otherwise
    (bf16, or no compiler), torch elsewhere. All give the same values up to float rounding."""
    appearance_dim: int = 0
    """Width of the per-training-image appearance code fed to the colour MLP (NeRF-W); 0: none."""
    appearance_images: int = 0
    """Rows of the appearance embedding: the training images, filled in by ``pipeline.fit_to_scene``."""
    coarse_to_fine: float = 0.0
    """Share of the training budget over which the hash grid's levels open one after another,
    coarsest first (0: every level from the start). Few photos from far apart let the fine levels
    paint each photo on its own floaters; opened late, they only add detail to a shape the coarse
    levels agreed on."""
    coarse_to_fine_levels: int = 4
    """Levels open from the start when ``coarse_to_fine`` is above 0."""
    color_basis: ColorBasis = "rgb"
    """The axes of the colour MLP's three outputs before the sigmoid: "rgb", or "opponent" (one
    luminance and two chroma axes, an orthonormal turn of RGB, so the same functions). Adam scales
    each weight's step by its own gradient's size, so on opponent axes the last layer's chroma rows
    take steps of their own instead of the luminance error's. Tried against fields that render grey
    and measured no gain on the registered room (docs/captures.md); the export folds it to RGB."""



class NGPField(nn.Module):
    """Instant-NGP's field (Mueller et al. 2022): the multi-resolution hash encoding of a point in
    the scene box, a one-hidden-layer MLP to density (truncated exp) and 15 geometry features, and
    a two-hidden-layer MLP from those and the view direction's spherical harmonics to colour.

    With ``appearance_dim`` > 0, a learned code per training image (NeRF-W's appearance embedding)
    joins the colour MLP's input, [SH, code, geo], so exposure and white balance that change between
    photos are explained there and not in the geometry; the density never sees it. Rays of no
    training image (held-out views, eval, render, the web viewer) get the mean of the training
    images' codes: one fixed appearance, "the average photo", which the web export folds into the
    colour MLP's first bias (``color_mlp_folded``)."""

    def __init__(self, cfg: NGPFieldConfig, space: SceneSpace):
        super().__init__()
        self.cfg = cfg
        self.space = space  # the model's (models.Model): the box, or all of space contracted
        self.encoding = HashGridEncoding(cfg.grid)
        self.density_mlp = mlp(self.encoding.out_dim, cfg.hidden_dim, 1, 1 + cfg.geo_feat_dim)
        self.color_mlp = mlp(cfg.sh_degree ** 2 + cfg.appearance_dim + cfg.geo_feat_dim, cfg.hidden_dim, 2, 3)
        self.appearance = appearance_embedding(cfg)
        if cfg.coarse_to_fine > 0:  # each level's weight on the encoding's output: a buffer, saved and exported
            self.register_buffer("level_weights", level_weights(cfg, 0.0))
        else:
            self.level_weights = None
        self.dtype = compute_dtype(cfg.precision)
        # rgb logits = z @ basis: a constant of the config, so not saved with the weights
        self.register_buffer("color_basis", color_basis(cfg.color_basis), persistent=False)

    def _mlp(self, net: nn.Sequential, x: torch.Tensor) -> torch.Tensor:
        """net(x) in the field's precision (the result in that dtype)."""
        backend = self.cfg.mlp_backend
        if backend == "torch" or (backend == "auto" and x.device.type != "cpu"):
            return reference_mlp(net, x, self.dtype)
        return fused_mlp(net, x, self.dtype, kernel="onednn" if backend == "fused" else "auto")

    def mlp_kernel(self, device: torch.device) -> str:
        """What ``_mlp`` runs on ``device``: "cpp" (the tiled C++ kernel), "fused" (the oneDNN node,
        or addmm off the CPU) or "torch" (nn.Sequential); for the log and the run's summary."""
        backend = self.cfg.mlp_backend
        if backend == "torch" or (backend == "auto" and device.type != "cpu"):
            return "torch"
        nets = (self.density_mlp, self.color_mlp)
        if backend != "fused" and all(cpp_runs(linear_layers(n), device, self.dtype) for n in nets):
            return "cpp"
        return "fused"

    def grid_parameters(self):
        return list(self.encoding.parameters())

    def mlp_parameters(self):
        return list(self.density_mlp.parameters()) + list(self.color_mlp.parameters())

    def appearance_parameters(self):
        return [] if self.appearance is None else list(self.appearance.parameters())

    def _appearance(self, n: int, camera_indices: Optional[torch.Tensor], like: torch.Tensor) -> torch.Tensor:
        """The codes of ``n`` rows (n, appearance_dim): each row's training image, or the mean code."""
        table = self.appearance.weight  # (images, appearance_dim)
        if camera_indices is None:
            return table.mean(0).to(like).expand(n, -1)
        return table[camera_indices].to(like)

    def color_mlp_folded(self) -> nn.Sequential:
        """The colour MLP for rays of no training image, on [SH, geo] alone, with RGB outputs: the
        mean code's columns of the first layer folded into its bias (b + W_app @ mean), and the
        colour basis into the last layer (W' = basis^T W, b' = basis^T b). Where neither applies,
        the MLP itself."""
        if self.appearance is None and self.color_basis is None:
            return self.color_mlp
        folded = copy.deepcopy(self.color_mlp)
        if self.color_basis is not None:
            last, basis_t = folded[-1], self.color_basis.t().to(folded[-1].weight)
            with torch.no_grad():
                last.weight.copy_(basis_t @ last.weight)
                last.bias.copy_(basis_t @ last.bias)
        if self.appearance is None:
            return folded
        first = folded[0]
        sh = self.cfg.sh_degree ** 2
        code = slice(sh, sh + self.cfg.appearance_dim)  # the input is [SH, code, geo]
        with torch.no_grad():
            w = first.weight  # (hidden, sh + appearance_dim + geo_feat_dim)
            keep = torch.cat([w[:, :code.start], w[:, code.stop:]], 1)  # (hidden, sh + geo_feat_dim)
            folded[0] = nn.Linear(keep.shape[1], keep.shape[0]).to(w)
            folded[0].weight.copy_(keep)
            folded[0].bias.copy_(first.bias + w[:, code] @ self.appearance.weight.mean(0))
        return folded

    def encoding_table(self) -> torch.Tensor:
        """The hash table (n_rows, F) with each level's weight folded in (the encoding is linear in
        its entries), so a reader without the schedule (the web bundle) encodes as this field does."""
        table = self.encoding.params.detach()
        if self.level_weights is None:
            return table
        sizes = torch.tensor(self.encoding.layout.sizes, device=table.device)
        return table * self.level_weights.to(table).repeat_interleave(sizes)[:, None]

    def open_levels(self, progress: float) -> None:
        """The training loop's schedule: the levels open at ``progress`` (coarse_to_fine)."""
        if self.level_weights is not None:
            self.level_weights.copy_(level_weights(self.cfg, progress))

    def _geometry(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        u = self.space.to_unit(x)  # (N, 3) in [0,1]^3: the box, or all of space contracted
        features = self.encoding(u)  # (N, L*F)
        if self.level_weights is not None:
            features = features * self.level_weights.repeat_interleave(self.cfg.grid.n_features_per_level)
        h = self._mlp(self.density_mlp, features)  # (N, 1 + geo), in the compute dtype
        sigma = trunc_exp(h[:, 0].float() + self.cfg.density_bias)
        return sigma, h[:, 1:]

    def density(self, x: torch.Tensor) -> torch.Tensor:
        """Density at world points (N, 3) -> (N,)."""
        return self._geometry(x)[0]

    def forward(self, x: torch.Tensor, d: torch.Tensor, ray_indices: Optional[torch.Tensor] = None,
                camera_indices: Optional[torch.Tensor] = None) -> tuple[torch.Tensor, torch.Tensor]:
        """x: (N, 3) world points, d: (N, 3) unit directions -> sigma (N,), rgb (N, 3).

        With ``ray_indices`` (N,), d holds one direction per ray (R, 3): the SH encoding is then
        computed once per ray instead of once per sample. ``camera_indices`` (long, one per row of
        d): each row's training image, for the appearance embedding; None: the mean code.
        """
        sigma, geo = self._geometry(x)
        view = sh_encode(d, self.cfg.sh_degree).to(geo.dtype)  # (len(d), sh_degree^2)
        if self.appearance is not None:  # (len(d), sh_degree^2 + appearance_dim): [SH, code]
            view = torch.cat([view, self._appearance(len(d), camera_indices, view)], -1)
        if ray_indices is not None:
            view = view[ray_indices]
        logits = self._mlp(self.color_mlp, torch.cat([view, geo], -1)).float()  # (N, 3)
        if self.color_basis is not None:
            logits = logits @ self.color_basis
        return sigma, torch.sigmoid(logits)


def color_basis(kind: ColorBasis) -> Optional[torch.Tensor]:
    """The colour MLP's output axes as rows (3, 3), in RGB: None for "rgb"; for "opponent", luminance
    (1, 1, 1)/sqrt 3 and the chroma axes (1, -1, 0)/sqrt 2 and (1, 1, -2)/sqrt 6, orthonormal."""
    if kind == "rgb":
        return None
    if kind != "opponent":
        raise ValueError(f"color_basis must be 'rgb' or 'opponent', got {kind!r}")
    rows = torch.tensor([[1.0, 1.0, 1.0], [1.0, -1.0, 0.0], [1.0, 1.0, -2.0]])
    return rows / rows.norm(dim=1, keepdim=True)


def appearance_embedding(cfg: NGPFieldConfig) -> Optional[nn.Embedding]:
    """One code per training image (None where ``appearance_dim`` is 0)."""
    if cfg.appearance_dim == 0:
        return None
    if cfg.appearance_images < 1:
        raise ValueError(f"appearance_dim {cfg.appearance_dim} needs appearance_images >= 1 (the training "
                         f"images, set by pipeline.fit_to_scene), got {cfg.appearance_images}")
    emb = nn.Embedding(cfg.appearance_images, cfg.appearance_dim)
    # Zeros: every image starts at the same (mean) code, so a fresh field is the plain field plus
    # zero-input columns; a code moves off zero only where its image's colours disagree with the rest.
    # (Small random codes would start images apart for no reason, and held-out views would see a
    # mean that no training image had.)
    nn.init.zeros_(emb.weight)
    return emb


def level_weights(cfg: NGPFieldConfig, progress: float) -> torch.Tensor:
    """Weights (L,) of the hash levels at ``progress`` of the budget: 1 for the first
    ``coarse_to_fine_levels``, then each next level ramps from 0 to 1 in turn, all open at
    ``coarse_to_fine``'s share (the ramp of BARF and Neuralangelo)."""
    n, start = cfg.grid.n_levels, min(cfg.coarse_to_fine_levels, cfg.grid.n_levels)
    share = min(progress / cfg.coarse_to_fine, 1.0) if cfg.coarse_to_fine > 0 else 1.0
    opened = start + share * (n - start)
    return (opened - torch.arange(n, dtype=torch.float32)).clamp(0.0, 1.0)


def max_resolution_from_scene(aabb: torch.Tensor, focal: float, camera_distance: float,
                              lo: int = 64, hi: int = 4096, unbounded: bool = False) -> int:
    """N_max where the finest level's cell is half a pixel's footprint at the scene centre (Nyquist).

    Contracted, the box fills the middle half of the grid's cube, so the grid must be twice as fine."""
    side = float((aabb[1] - aabb[0]).max()) * (2.0 if unbounded else 1.0)
    footprint = camera_distance / max(focal, 1e-6)  # world units per pixel at the centre
    return int(min(max(2.0 * side / footprint, lo), hi))
