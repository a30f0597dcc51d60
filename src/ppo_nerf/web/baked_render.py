"""The PyTorch reference renderer of a baked bundle (the march in ``web/baked_bundle.py``'s docstring). All
rays march together in float32, one lattice sample per iteration, as the viewer's fragment shader does
per pixel; ``static/baked.js`` is the same code in GLSL, line for line.

An unbounded bundle marches the contracted layout of ``ppo_nerf/space.py`` instead (:func:`march_unbounded`):
the rays' own segments out to the far plane, at equal steps of s, where a voxel of the contracted lattice
spans about the same number of steps near the box and far out in the shell. An empty voxel cannot be jumped
past exactly there (the box of empty voxels is curved in world space), so the march estimates the skip from
the contracted point's speed over this step: the whole free distance first, kept where the sample it lands
on still lies in the box of empty voxels, else SKIP_TRIES' shorter skip, checked the same way, else one step.
The check costs arithmetic, not a fetch; the tests hold the march to what one without skipping renders."""

from __future__ import annotations

import torch

from ppo_nerf.data.cameras import Cameras, camera_rays
from ppo_nerf.rendering import alpha_from_optical_depth
from ppo_nerf.space import contracted_edges, contracted_span

from .bake import lattice_lengths
from .baked_bundle import BakedScene

SKIP_TRIES = (1.0, 0.5)
"""The fractions of an empty voxel's free distance (D - 1 voxels) an unbounded march tries to skip, in turn, at
the contracted point's speed over its current step; the first whose landing sample stays within the free
voxels is taken, else one step. The speed changes along a skip in the shell: on the room's test views the whole
distance lands outside on 13 % of the empty samples, and the march takes 46.4 fetches a pixel where the half
alone took 64.9 (docs/benchmarks.md)."""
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


def _colour(scene: BakedScene, texel: torch.Tensor, flat: torch.Tensor, unit: torch.Tensor) -> torch.Tensor:
    """The colour (R, 3) of occupied voxels ``texel`` at flat indices ``flat``, seen along unit directions."""
    colour = texel[:, :3].float() / 255.0
    if scene.sheen is None:
        return colour
    return (colour + (scene.sheen[flat] * unit).sum(-1, keepdim=True)).clamp(0.0, 1.0)


def _start(count: int):
    """A march's state for ``count`` rays: sample index i, transmittance T, colour C (R, 3), opacity, fetches n
    and occupied samples (hits)."""
    zeros = lambda: torch.zeros(count, dtype=torch.int64)  # noqa: E731
    return zeros(), torch.ones(count), torch.zeros(count, 3), torch.zeros(count), zeros(), zeros()


def _result(scene: BakedScene, C, opacity, n, hits, iterations, checks) -> dict[str, torch.Tensor]:
    """What :func:`march` returns: the colour on the background, and the counts."""
    rgb = C + (1.0 - opacity)[:, None] * scene.background
    return {"rgb": rgb.clamp(0.0, 1.0), "opacity": opacity, "samples": n, "hits": hits, "iterations": iterations,
            "checks": checks}


def _composite(T, C, opacity, hit, alpha, colour):
    """Front-to-back compositing of one sample per ray where ``hit`` (R,): transmittance T (R,), colour C (R, 3)
    and opacity (R,) after a sample of opacity ``alpha`` (R,) and ``colour`` (R, 3)."""
    w = torch.where(hit, T * alpha, torch.zeros_like(T))
    return torch.where(hit, T * (1.0 - alpha), T), C + w[:, None] * colour, opacity + w


@torch.no_grad()
def march(scene: BakedScene, o: torch.Tensor, d: torch.Tensor) -> dict[str, torch.Tensor]:
    """rgb (R, 3) on the background, opacity (R,), samples (R,): the texel fetches each ray made (one a sample:
    the viewer packs the sheen beside the voxel in one RGBA16UI texel), hits (R,): the occupied ones (each reads
    and adds the sheen), iterations (R,): the march's steps (an unbounded one's outside the grid fetch nothing),
    checks (R,): where an unbounded march checked its skips' landing samples (none in a bounded one)."""
    if scene.unbounded:
        return march_unbounded(scene, o, d)
    o, d = o.float(), d.float()
    unit = d / d.norm(dim=-1, keepdim=True)  # GLSL's normalize(d)
    lo, hi = scene.aabb
    ext = hi - lo
    dims, step = scene.dims, scene.step
    near, far = slab(scene, o, d)
    i, T, C, opacity, n, hits = _start(len(o))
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
        hits += hit.long()
        T, C, opacity = _composite(T, C, opacity, hit, alpha, _colour(scene, texel, flat, unit))
        te = box_exit(scene, o, d, v, texel[:, 0])
        jump = torch.ceil(((te - near) / step - 0.5).clamp(max=MAX_LATTICE)).long()
        i = torch.where(occupied, i + 1, torch.maximum(i + 1, jump))
    return _result(scene, C, opacity, n, hits, n, torch.zeros_like(n))


@torch.no_grad()
def march_unbounded(scene: BakedScene, o: torch.Tensor, d: torch.Tensor, skip: bool = True) -> dict[str, torch.Tensor]:
    """:func:`march` of an unbounded bundle (module docstring); ``skip=False`` steps through every sample (the
    reference its skipping is held to)."""
    o, d = o.float(), d.float()
    unit = d / d.norm(dim=-1, keepdim=True)
    rays = scene.space.ray_bundle(o, unit)
    span = contracted_span(rays)
    ds, r, dims, first = scene.step, scene.resolution, scene.dims, scene.first
    half = float(scene.space.half)
    i, T, C, opacity, n, hits = _start(len(o))
    iterations = torch.zeros(len(o), dtype=torch.int64)  # with the samples outside the grid's box (no fetch)
    checks = torch.zeros(len(o), dtype=torch.int64)  # the skips' landing checks (arithmetic, no fetch)
    active = span > 0

    def sample(index):
        """The interval t (R, 2) of each ray's sample ``index`` (R,) and its voxel g (R, 3) on the whole lattice."""
        s0 = index.float() * ds
        t = contracted_edges(rays, torch.stack([s0, s0 + ds], -1))
        x = o + unit * (0.5 * (t[:, 0] + t[:, 1]))[:, None]
        return t, (scene.space.to_unit(x) * r).floor().long().clamp(0, r - 1)

    for _ in range(scene.max_steps):
        active = active & (i.float() * ds < span) & (T >= scene.early_termination)
        if not bool(active.any()):
            break
        t, g = sample(i)
        v = g - first
        inside = ((v >= 0) & (v < dims)).all(-1)
        vc = torch.minimum(v.clamp_min(0), dims - 1)
        flat = (vc[:, 0] * dims[1] + vc[:, 1]) * dims[2] + vc[:, 2]
        texel = scene.voxels[flat]
        iterations += active.long()
        n += (active & inside).long()
        q = torch.where(inside, texel[:, 3], torch.zeros_like(texel[:, 3]))
        occupied = q > 0
        h = lattice_lengths(half, (g.float() + 0.5) / r, r)
        alpha = alpha_from_optical_depth(scene.alpha[q] * (t[:, 1] - t[:, 0]) / h)
        hit = active & occupied
        hits += hit.long()
        T, C, opacity = _composite(T, C, opacity, hit, alpha, _colour(scene, texel, flat, unit))
        step = torch.ones_like(i)
        if skip:
            # free voxels around: the distance field inside the grid's box, the distance to the box outside it
            free = torch.where(inside, texel[:, 0], torch.maximum(-v, v - (dims - 1)).amax(-1))
            ends = scene.space.to_unit(o[:, None, :] + unit[:, None, :] * t[:, :, None])  # (R, 2, 3)
            moved = (ends[:, 1] - ends[:, 0]).abs().amax(-1).clamp_min(1e-12)  # grid units over this step
            ahead = torch.ones_like(i)
            chosen = occupied.clone()
            for fraction in SKIP_TRIES:
                a = (fraction * (free - 1).float() / r / moved).clamp(max=float(scene.max_steps)).floor().long()
                checks += (active & ~chosen).long()
                lands = (sample(i + a)[1] - g).abs().amax(-1) <= free - 1
                ahead = torch.where(~chosen & lands, a, ahead)
                chosen |= lands
            step = torch.maximum(step, ahead)
        i = i + step
    return _result(scene, C, opacity, n, hits, iterations, checks)


def render_baked(scene: BakedScene, cameras: Cameras, index: int, chunk: int = 1 << 14) -> dict[str, torch.Tensor]:
    """One camera's image from the baked grid: rgb (H, W, 3), opacity (H, W), samples_per_ray (H, W) (voxel
    fetches), hits_per_ray (H, W) (the occupied ones), iterations_per_ray (H, W) (the march's steps),
    checks_per_ray (H, W) (an unbounded march's landing checks)."""
    origins, directions = camera_rays(cameras, index)
    parts = [march(scene, origins[a:a + chunk].cpu(), directions[a:a + chunk].cpu())
             for a in range(0, len(origins), chunk)]
    h, w = cameras.height, cameras.width
    return {"rgb": torch.cat([p["rgb"] for p in parts]).view(h, w, 3),
            "opacity": torch.cat([p["opacity"] for p in parts]).view(h, w),
            "samples_per_ray": torch.cat([p["samples"] for p in parts]).view(h, w).float(),
            "hits_per_ray": torch.cat([p["hits"] for p in parts]).view(h, w).float(),
            "iterations_per_ray": torch.cat([p["iterations"] for p in parts]).view(h, w).float(),
            "checks_per_ray": torch.cat([p["checks"] for p in parts]).view(h, w).float()}
