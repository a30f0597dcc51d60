"""The PyTorch reference renderer of a baked bundle (the march in ``web/baked_bundle.py``'s docstring). All
rays march together in float32, one lattice sample per iteration, as the viewer's fragment shader does
per pixel; ``static/baked.js`` is the same code in GLSL, line for line."""

from __future__ import annotations

import torch

from ppo_nerf.data.cameras import Cameras, camera_rays

from .baked_bundle import BakedScene

BIG = 1e30
"""The exit distance along an axis the ray does not move along."""
MAX_LATTICE = 1e7
"""Largest lattice index a jump computes (keeps the float -> int conversion defined)."""


def slab(scene: BakedScene, o: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """near, far of each ray against the grid's box, as glsl.js's intersectBox (the 1e-12 guard, near >= 0)."""
    lo, hi = scene.aabb
    dd = torch.where(d.abs() < 1e-12, torch.full_like(d, 1e-12), d)
    inv = 1.0 / dd
    t0, t1 = (lo - o) * inv, (hi - o) * inv
    near = torch.minimum(t0, t1).amax(-1).clamp_min(0.0)
    far = torch.maximum(torch.maximum(t0, t1).amin(-1), near)
    return near, far


def box_exit(scene: BakedScene, o, d, v, dist) -> torch.Tensor:
    """Where each ray leaves the box of voxels within ``dist - 1`` of voxel ``v`` (R, 3) int."""
    lo, hi = scene.aabb
    h = (hi - lo) / scene.dims.float()
    reach = (dist - 1)[:, None]
    blo = lo + (v - reach).float() * h
    bhi = lo + (v + 1 + reach).float() * h
    bound = torch.where(d > 0, bhi, blo)
    exits = torch.where(d.abs() < 1e-12, torch.full_like(d, BIG), (bound - o) / d)
    return exits.amin(-1)


@torch.no_grad()
def march(scene: BakedScene, o: torch.Tensor, d: torch.Tensor) -> dict[str, torch.Tensor]:
    """rgb (R, 3) on the background, opacity (R,), samples (R,): the voxel fetches each ray made, fetches (R,):
    those and the sheen's."""
    o, d = o.float(), d.float()
    unit = d / d.norm(dim=-1, keepdim=True)  # GLSL's normalize(d)
    lo, hi = scene.aabb
    ext = hi - lo
    dims, step = scene.dims, scene.step
    near, far = slab(scene, o, d)
    i = torch.zeros(len(o), dtype=torch.int64)
    T = torch.ones(len(o))
    C = torch.zeros(len(o), 3)
    opacity = torch.zeros(len(o))
    n = torch.zeros(len(o), dtype=torch.int64)
    hits = torch.zeros(len(o), dtype=torch.int64)
    active = far > near
    for _ in range(scene.max_steps):
        t = near + (i.float() + 0.5) * step
        active = active & (t < far) & (T >= scene.early_termination)
        if not bool(active.any()):
            break
        u = ((o + d * t[:, None] - lo) / ext).clamp(0.0, 1.0)
        v = torch.minimum((u * dims.float()).floor().long().clamp_min(0), dims - 1)
        flat = (v[:, 0] * dims[1] + v[:, 1]) * dims[2] + v[:, 2]
        texel = scene.voxels[flat]
        n += active.long()
        occupied = texel[:, 3] > 0
        alpha = scene.alpha[texel[:, 3]]
        hit = active & occupied
        w = torch.where(hit, T * alpha, torch.zeros_like(T))
        colour = texel[:, :3].float() / 255.0
        if scene.sheen is not None:
            colour = (colour + (scene.sheen[flat] * unit).sum(-1, keepdim=True)).clamp(0.0, 1.0)
            hits += hit.long()
        C += w[:, None] * colour
        opacity += w
        T = torch.where(hit, T * (1.0 - alpha), T)
        te = box_exit(scene, o, d, v, texel[:, 0])
        jump = torch.ceil(((te - near) / step - 0.5).clamp(max=MAX_LATTICE)).long()
        i = torch.where(occupied, i + 1, torch.maximum(i + 1, jump))
    rgb = C + (1.0 - opacity)[:, None] * scene.background
    return {"rgb": rgb.clamp(0.0, 1.0), "opacity": opacity, "samples": n, "fetches": n + hits}


def render_baked(scene: BakedScene, cameras: Cameras, index: int, chunk: int = 1 << 14) -> dict[str, torch.Tensor]:
    """One camera's image from the baked grid: rgb (H, W, 3), opacity (H, W), samples_per_ray (H, W) (voxel
    fetches), fetches_per_ray (H, W) (with the sheen's)."""
    origins, directions = camera_rays(cameras, index)
    parts = [march(scene, origins[a:a + chunk].cpu(), directions[a:a + chunk].cpu())
             for a in range(0, len(origins), chunk)]
    h, w = cameras.height, cameras.width
    return {"rgb": torch.cat([p["rgb"] for p in parts]).view(h, w, 3),
            "opacity": torch.cat([p["opacity"] for p in parts]).view(h, w),
            "samples_per_ray": torch.cat([p["samples"] for p in parts]).view(h, w).float(),
            "fetches_per_ray": torch.cat([p["fetches"] for p in parts]).view(h, w).float()}
