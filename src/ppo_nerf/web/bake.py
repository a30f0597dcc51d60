"""``ppo-nerf export --format baked``: the trained field sampled once into a voxel grid the viewer reads with
one texel fetch per sample and no field arithmetic (a PlenOctree-style baked grid; docs/web.md says why this
one).

Voxels have the sides of a ``resolution``^3 lattice over the scene box (an unbounded scene: over the grids'
[0, 1]^3, the contracted space of ``ppo_nerf/space.py``, where the inner box takes the middle half), but the grid
keeps only the lattice's smallest box that holds every occupied voxel: (nx, ny, nz) voxels, one RGBA8 texel each,
i along x, k along z (flat index ``(i ny + j) nz + k``). The object's own box, not the scene's, so the same
texture memory buys finer voxels:

- an occupied voxel: a = q in 1..255, its opacity over one voxel's length h, ``1 - exp(-sigma h)``, times 255
  (unbounded: h the voxel's world length where it is, :func:`lattice_lengths`, which grows as the contraction
  shrinks space);
  rgb its colour, fitted to the field's colours at its centre seen from the training cameras (or a Fibonacci
  sphere where the run has none), each weighted by how squarely it faces the surface (the density's
  gradient): a direction from behind the surface was never trained, and its colour is anything. With
  ``colour = "sh1-grey"`` (the default) the colour follows the view: ``rgb + k . d`` for the ray's unit
  direction d, k (3) shared by the three channels (a white sheen: the degree-1 spherical harmonics with one
  set of coefficients), stored in ``baked.sheen`` (the viewer packs it beside the voxel, one RGBA16UI texel);
  with ``"diffuse"``, rgb alone (the weighted mean);
- an empty voxel (a = 0): r = D, the Chebyshev distance in voxels to the nearest occupied one (capped at
  255), so a ray skips the (2D - 1)^3 voxels around it that are all empty in one step.

``baked.alpha`` holds each q's opacity over one marching step (float32, 256 entries): the viewer and the
PyTorch reference (``web/baked_render.py``) read the same numbers, so the step length is no float to agree on.
An unbounded bundle's steps vary along the ray, so it holds ``baked.thickness`` instead: each q's optical
thickness over its voxel's length, ``-log(1 - q / 255)``, and a step of length dt through a voxel of length h
has the opacity ``1 - exp(-thickness[q] dt / h)``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Optional

import numpy as np
import torch
import torch.nn.functional as F

from ppo_nerf.errors import PPONeRFError
from ppo_nerf.models import NGPModel
from ppo_nerf.rendering import alpha_from_density

BAKED_KIND = "baked"
"""``manifest["kind"]`` of a baked bundle (a neural one says "neural", or nothing: bundles before the key)."""
VOXELS = "baked.voxels"
ALPHA = "baked.alpha"
THICKNESS = "baked.thickness"
SHEEN = "baked.sheen"
"""uint8 (nx, ny, nz, 4): an occupied voxel's k as ``128 + round(127 k / sheen_scale)`` in its first three
bytes (the fourth is 0, as are the empty voxels': never read)."""
COLOURS = ("sh1-grey", "diffuse")
SHEEN_QUANTILE = 0.999
"""The quantile of |k| over the occupied voxels that sets sheen_scale: the rarer larger ones are clipped to it,
and the rest keep their 8 bits of resolution."""
FACING_FLOOR = 1e-4
"""Weight of a view direction that meets the surface from behind: the mean stays defined where none faces it."""
MAX_DISTANCE = 255
"""Cap of the distance a voxel's r stores (uint8)."""


@dataclass
class BakeConfig:
    """How the field is sampled into the grid."""

    resolution: int = 256
    """Voxels per side of the scene box (the voxel's size); the grid itself spans only the occupied part."""
    samples_per_voxel: float = 2.0
    """Marching steps per voxel side (the step is the smallest voxel side / this)."""
    directions: int = 16
    """View directions the colour is fitted to: towards this many training cameras, evenly spaced in their
    order (a Fibonacci sphere of this many where the run records no cameras)."""
    colour: str = "sh1-grey"
    """How a voxel's colour follows the view: "sh1-grey" (default), a base colour plus k . d with k shared by
    the channels (8 bytes a voxel instead of 4, in the same one texel fetch; 0.89 dB below the field on lego
    where the diffuse mean is 2.21 below, docs/benchmarks.md), or "diffuse", the weighted mean alone."""
    supersample: int = 1
    """Density points per voxel side, averaged (a box-filtered density, so that thin parts are not missed
    between centres). 1, the centre alone, is as good on lego at 256: 0.04 dB closer to the photos and
    0.15 dB closer to the field than 2 (docs/benchmarks.md)."""
    min_code: Optional[int] = None
    """Voxels whose opacity code (255 times the opacity over the voxel) is below this are baked empty; None: 1
    for a bounded scene, UNBOUNDED_MIN_CODE for an unbounded one. A capture's faint fog stops the distance
    field's jumps and costs samples, not colour; an object's thin parts, a voxel's fraction, are faint too, and
    lego loses 0.7 dB at 16 (docs/benchmarks.md)."""
    early_termination: float = 1e-2
    """Transmittance below which the viewer stops a ray: what is left behind it is at most 1 % of the pixel;
    1e-2 takes 12 % fewer samples than 1e-3 on the room for 0.01 dB (docs/benchmarks.md)."""
    chunk: int = 1 << 16
    """Points per field evaluation while baking."""


UNBOUNDED_MIN_CODE = 16
"""The default min_code of an unbounded scene: on the room, 16 takes 12 % fewer samples than 8 for 0.09 dB, and
8 costs nothing against 1 (docs/benchmarks.md)."""


def min_code(model: NGPModel, cfg: BakeConfig) -> int:
    """The smallest opacity code baked as occupied (BakeConfig.min_code, or its default for the scene)."""
    if cfg.min_code is not None:
        if not 1 <= int(cfg.min_code) <= 255:
            raise PPONeRFError(f"--bake-min-code {cfg.min_code}: an opacity code is 1 to 255")
        return int(cfg.min_code)
    return UNBOUNDED_MIN_CODE if model.space.unbounded else 1


def fibonacci_directions(n: int) -> torch.Tensor:
    """n unit vectors spread evenly over the sphere (n, 3)."""
    i = torch.arange(n, dtype=torch.float64) + 0.5
    z = 1.0 - 2.0 * i / n
    phi = math.pi * (1.0 + math.sqrt(5.0)) * i
    r = (1.0 - z * z).sqrt()
    return torch.stack([r * phi.cos(), r * phi.sin(), z], -1).float()


def voxel_size(model: NGPModel, resolution: int) -> float:
    """The length of a voxel's smallest side in world units (unbounded: in the inner box, where it is least)."""
    if model.space.unbounded:
        return float(model.space.half) * 4.0 / resolution  # the grids' [0, 1] spans [-2, 2] half-sizes
    return float((model.space.aabb[1] - model.space.aabb[0]).float().min()) / resolution


def step_length(model: NGPModel, cfg: BakeConfig) -> float:
    """The marching step: world units (bounded), or units of the contracted layout's s (unbounded: half-sizes
    inside the box, where a step is the same fraction of a voxel)."""
    if model.space.unbounded:
        return float(np.float32(4.0 / cfg.resolution / cfg.samples_per_voxel))
    return float(np.float32(voxel_size(model, cfg.resolution) / cfg.samples_per_voxel))


def lattice_lengths(half: float, unit: torch.Tensor, resolution: int) -> torch.Tensor:
    """The world length h (N,) of an unbounded lattice's voxels at grid coordinates ``unit`` (N, 3): the inner
    box's voxel length times the contraction's stretch, |x_n|^2 with |x_n| the max norm in box units (at least 1),
    from the max norm m of the contracted point: |x_n| = 1 / (2 - m). The viewer computes the same from the
    voxel's centre."""
    m = (4.0 * unit - 2.0).abs().amax(-1)
    n = 1.0 / (2.0 - m.clamp(1.0, 2.0 - 1e-6))
    return half * 4.0 / resolution * n * n


def _candidates(model: NGPModel, r: int) -> torch.Tensor:
    """Flat indices of the voxels worth evaluating: those in occupied cells of the model's occupancy grid (the
    cells the neural renderer samples), or every voxel where the model has no grid."""
    grid = getattr(model.sampler, "grid", model.sampler)
    binary = getattr(grid, "binary", None)
    if binary is None:
        return torch.arange(r ** 3)
    g = grid.cfg.resolution
    occ = binary.view(g, g, g).cpu()  # the voxel indices live on the CPU, whatever device the model is on
    idx = (torch.arange(r) * g) // r  # the grid cell of each voxel's centre along one axis
    return torch.nonzero(occ[idx][:, idx][:, :, idx].reshape(-1)).squeeze(1)


def _device(model: NGPModel) -> torch.device:
    """Where the model's field runs (``export --device``): the points go there, the voxels stay on the CPU."""
    return model.field.encoding.params.device


def _unit_points(flat: torch.Tensor, r: int, offset: torch.Tensor) -> torch.Tensor:
    i, j, k = flat // (r * r), (flat // r) % r, flat % r
    return (torch.stack([i, j, k], -1).float() + offset) / r


@torch.no_grad()
def _density(model: NGPModel, flat: torch.Tensor, cfg: BakeConfig) -> torch.Tensor:
    """Mean density over supersample^3 points per voxel."""
    s, dev = cfg.supersample, _device(model)
    sub = (torch.stack(torch.meshgrid(*[torch.arange(s)] * 3, indexing="ij"), -1).view(-1, 3).float() + 0.5) / s
    out = torch.zeros(len(flat))
    for a in range(0, len(flat), max(cfg.chunk // len(sub), 1)):
        part = flat[a:a + max(cfg.chunk // len(sub), 1)]
        u = (_unit_points(part, cfg.resolution, torch.zeros(3))[:, None, :] + sub / cfg.resolution).view(-1, 3)
        out[a:a + len(part)] = model.field.density(model.space.from_unit(u.to(dev))).view(len(part), -1).mean(1).cpu()
    return out


def view_directions(points: torch.Tensor, cameras: Optional[torch.Tensor], n: int) -> torch.Tensor:
    """(P, V, 3) unit directions along which voxel centres ``points`` (P, 3) are seen: from ``n`` of the
    training ``cameras`` (C, 3) world positions, evenly spaced in their order, or a Fibonacci sphere of ``n``."""
    if cameras is None or len(cameras) == 0:
        return fibonacci_directions(n).to(points)[None].expand(len(points), -1, -1)
    pick = cameras[torch.linspace(0, len(cameras) - 1, min(n, len(cameras))).round().long()].to(points)
    return F.normalize(points[:, None, :] - pick[None], dim=-1)


def fit_colour(dirs: torch.Tensor, w: torch.Tensor, rgb: torch.Tensor, colour: str
               ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """base (P, 3) and k (P, 3) (None for "diffuse") of the colour ``base + k . d`` that fits the field's
    colours ``rgb`` (P, V, 3), seen along ``dirs`` (P, V, 3) with weights ``w`` (P, V), by weighted least
    squares ("diffuse": the weighted mean, k = 0)."""
    if colour == "diffuse":
        return (w[..., None] * rgb).sum(1) / w.sum(1, keepdim=True), None
    # unknowns u = [base (3), k (3)]; each view gives three equations rgb_v[c] = base[c] + dirs_v . k
    design = torch.cat([torch.eye(3, dtype=rgb.dtype).expand(*dirs.shape[:2], 3, 3),
                        dirs[:, :, None, :].expand(-1, -1, 3, -1)], -1).flatten(1, 2)  # (P, V*3, 6)
    wv = w.repeat_interleave(3, 1)[..., None]  # (P, V*3, 1)
    # the ridge keeps k defined where all views come from one side (or there is a single one)
    gram = design.transpose(1, 2) @ (wv * design) + 1e-4 * torch.eye(6, dtype=rgb.dtype)
    u = torch.linalg.solve(gram, design.transpose(1, 2) @ (wv * rgb.flatten(1, 2)[..., None]))[..., 0]  # (P, 6)
    return u[:, :3], u[:, 3:]


def _colour(model: NGPModel, flat: torch.Tensor, cfg: BakeConfig, cameras: Optional[torch.Tensor]
            ) -> tuple[torch.Tensor, Optional[torch.Tensor]]:
    """Each voxel's base colour and k (V, 3) (k None for "diffuse"), fitted to the field's colours at its
    centre (:func:`fit_colour`), each view weighted by how squarely it meets the surface (its cosine with
    the density gradient, at least FACING_FLOOR)."""
    dev = _device(model)
    n = cfg.directions if cameras is None else min(cfg.directions, len(cameras))
    base = torch.zeros(len(flat), 3)
    sheen = None if cfg.colour == "diffuse" else torch.zeros(len(flat), 3)
    step = max(cfg.chunk // n, 1)
    for a in range(0, len(flat), step):
        part = flat[a:a + step]
        x = model.space.from_unit(_unit_points(part, cfg.resolution, torch.full((3,), 0.5)).to(dev))
        with torch.enable_grad():
            x.requires_grad_(True)
            (grad,) = torch.autograd.grad(model.field.density(x).sum(), x)
        x = x.detach()
        d = view_directions(x, cameras, n)  # (P, V, 3)
        w = (d * F.normalize(grad, dim=-1)[:, None, :]).sum(-1).clamp_min(0.0) + FACING_FLOOR  # (P, V)
        with torch.no_grad():
            _, rgb = model.field(x[:, None, :].expand(-1, d.shape[1], -1).reshape(-1, 3), d.reshape(-1, 3))
        b, k = fit_colour(d, w, rgb.view(len(part), -1, 3), cfg.colour)
        base[a:a + len(part)] = b.cpu()
        if sheen is not None:
            sheen[a:a + len(part)] = k.cpu()
    return base, sheen


def sheen_codes(k: torch.Tensor) -> tuple[torch.Tensor, float]:
    """uint8 codes (V, 3) of k (V, 3) and the scale they are in: ``128 + round(127 k / scale)``, 1..255, the
    scale the SHEEN_QUANTILE of |k| (at least 1e-3)."""
    mags = k.abs().flatten().double().numpy()
    scale = float(np.float32(max(float(np.quantile(mags, SHEEN_QUANTILE)) if len(mags) else 0.0, 1e-3)))
    return (128.0 + torch.round(127.0 * (k / scale).clamp(-1.0, 1.0))).to(torch.uint8), scale


def sheen_values(codes: torch.Tensor, scale: float) -> torch.Tensor:
    """k (float32) of uint8 ``codes``: the decoding the viewer's shader does, in the same order."""
    return (codes.float() - 128.0) / 127.0 * float(np.float32(scale))


def chebyshev_distance(occupied: torch.Tensor, cap: int = MAX_DISTANCE) -> torch.Tensor:
    """uint8 (r, r, r): 0 where occupied, else the Chebyshev distance in voxels to the nearest occupied voxel
    (at most ``cap``): grown one 3x3x3 dilation at a time."""
    dist = torch.full(occupied.shape, cap, dtype=torch.int32)
    dist[occupied] = 0
    reach = occupied.float()[None, None]
    for d in range(1, cap):
        if bool(reach.bool().all()):
            break
        grown = F.max_pool3d(reach, 3, stride=1, padding=1)
        dist[(grown[0, 0] > 0) & (reach[0, 0] == 0)] = d
        reach = grown
    return dist.to(torch.uint8)


def thickness_table() -> np.ndarray:
    """float32 (256,): the optical thickness over its voxel of a voxel whose opacity over it is q / 255 (q = 255:
    that of half a code below it, as the quantization rounded)."""
    q = np.arange(256, dtype=np.float64) / 255.0
    q[255] = 254.5 / 255.0
    return (-np.log1p(-q)).astype(np.float32)


def alpha_table(step: float, voxel: float) -> np.ndarray:
    """float32 (256,): the opacity over one step of a voxel whose opacity over its side is q / 255."""
    q = np.arange(256, dtype=np.float64) / 255.0
    with np.errstate(divide="ignore"):
        a = 1.0 - np.exp(np.log1p(-q) * (step / voxel))
    a[255] = 1.0
    return a.astype(np.float32)


@dataclass
class BakedGrid:
    """What :func:`bake` makes: the voxels of the occupied box and what places them in the world."""

    voxels: np.ndarray  # (nx, ny, nz, 4) uint8
    alpha: np.ndarray  # (256,) float32: each q's opacity over one marching step (unbounded: its thickness)
    sheen: Optional[np.ndarray]  # (nx, ny, nz, 4) uint8: SHEEN's codes, or None (colour "diffuse")
    sheen_scale: float  # the codes' scale (0 without them)
    first: tuple[int, int, int]  # the box's first voxel on the resolution^3 lattice of the scene box
    box: tuple[list[float], list[float]]  # the box in world units (unbounded: grid units): lo, hi (x, y, z)


def occupied_box(ijk: torch.Tensor, r: int) -> tuple[torch.Tensor, torch.Tensor]:
    """First voxel and size (3,) int of the smallest box of the r^3 lattice holding every voxel ``ijk`` (N, 3)
    (a single voxel at the lattice's corner where there is none)."""
    if len(ijk) == 0:
        return torch.zeros(3, dtype=torch.int64), torch.ones(3, dtype=torch.int64)
    first = ijk.amin(0)
    return first, ijk.amax(0) + 1 - first


@torch.no_grad()
def bake(model: NGPModel, cfg: BakeConfig, cameras: Optional[torch.Tensor] = None) -> BakedGrid:
    """The baked grid of ``model``; ``cameras`` (C, 3): the training cameras' world positions, if known."""
    if cfg.colour not in COLOURS:
        raise PPONeRFError(f"--bake-colour {cfg.colour}: not one of {', '.join(COLOURS)}")
    model = model.eval()
    r = cfg.resolution
    h = voxel_size(model, r)
    flat = _candidates(model, r)
    sigma = _density(model, flat, cfg)
    if model.space.unbounded:  # each voxel's own world length
        h = lattice_lengths(float(model.space.half), _unit_points(flat, r, torch.full((3,), 0.5)), r)
    q = torch.round(alpha_from_density(sigma, h).clamp(0, 1) * 255.0).to(torch.uint8)
    keep = q >= min_code(model, cfg)
    flat, q = flat[keep], q[keep]
    base, k = _colour(model, flat, cfg, cameras)
    rgb = torch.round(base.clamp(0, 1) * 255.0).to(torch.uint8)
    ijk = torch.stack([flat // (r * r), (flat // r) % r, flat % r], -1)
    first, size = occupied_box(ijk, r)
    nx, ny, nz = size.tolist()
    local = ijk - first
    at = (local[:, 0] * ny + local[:, 1]) * nz + local[:, 2]
    voxels = torch.zeros(nx * ny * nz, 4, dtype=torch.uint8)
    occupied = torch.zeros(nx * ny * nz, dtype=torch.bool)
    occupied[at] = True
    voxels[:, 0] = chebyshev_distance(occupied.view(nx, ny, nz)).view(-1)
    voxels[at, :3] = rgb
    voxels[at, 3] = q
    sheen, scale = None, 0.0
    if k is not None:
        codes, scale = sheen_codes(k)
        sheen = torch.zeros(nx * ny * nz, 4, dtype=torch.uint8)
        sheen[at, :3] = codes
        sheen = sheen.view(nx, ny, nz, 4).numpy()
    if model.space.unbounded:
        lo, hi = torch.zeros(3, dtype=torch.float64), torch.ones(3, dtype=torch.float64)
        table = thickness_table()
    else:
        lo, hi = model.space.aabb.detach().cpu().double()
        table = alpha_table(step_length(model, cfg), h)
    side = (hi - lo) / r
    box = ((lo + first.double() * side).tolist(), (lo + (first + size).double() * side).tolist())
    return BakedGrid(voxels=voxels.view(nx, ny, nz, 4).numpy(), alpha=table,
                     sheen=sheen, sheen_scale=scale, first=tuple(first.tolist()), box=box)
