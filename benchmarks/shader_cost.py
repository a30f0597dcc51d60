"""Shader cost per pixel of the WebGL2 viewer, counted from a bundle's manifest (no browser): texel fetches,
multiply-adds and policy weight reads per pixel, and what 800x800 at 60 fps would ask of a GPU.
Used by ``benchmarks/browser_frame_time.py``.
"""

from __future__ import annotations

import math

import numpy as np

PIXELS_800_60 = 800 * 800 * 60


def field_cost(m: dict) -> dict:
    """Per field evaluation: hash-table texel fetches and multiply-adds of the two MLPs."""
    t = m["tensors"]
    macs = sum(int(np.prod(t[f"{n}.weight"]["shape"])) for n in m["field"]["density_mlp"] + m["field"]["color_mlp"])
    return {"fetches": 8 * m["field"]["grid"]["n_levels"], "macs": macs}


def policy_cost(m: dict) -> dict:
    """Per pixel: the actor MLP without the origin columns (folded on the CPU), its weight reads (vec4
    loads from uniform blocks, or texel fetches where the GPU's blocks are too small) and the grid fetches."""
    p = m["sampler"]["ppo"]
    n_pos = 3 * (1 + 2 * p["pos_freqs"])
    macs, tiles = 0, 0
    for i, n in enumerate(p["policy"]):
        out, inp = m["tensors"][f"{n}.weight"]["shape"]
        inp -= n_pos if i == 0 else 0
        macs += out * inp
        tiles += math.ceil(out / 4) * math.ceil(inp / 4)
    return {"macs": macs, "weight_reads": 4 * tiles, "fetches": m["sampler"]["n_bins"]}


def pixel_cost(m: dict, mode: str, spp: float) -> dict:
    f = field_cost(m)
    k = m["sampler"]["n_bins"]
    fetches, macs, weight_reads = spp * f["fetches"], spp * f["macs"], 0
    if mode == "occupancy":
        fetches += k
    if mode == "ppo":
        p = policy_cost(m)
        fetches += p["fetches"]
        macs += p["macs"]
        weight_reads = p["weight_reads"]
    return {"fetches": fetches, "macs": macs, "policy_weight_reads": weight_reads}


def at_800x800_60fps(cost: dict) -> dict:
    return {"tmac_per_s": cost["macs"] * PIXELS_800_60 / 1e12, "gfetch_per_s": cost["fetches"] * PIXELS_800_60 / 1e9}


BAKED_RAY_MACS = 30
"""Per pixel of the baked pass: the camera ray (3x3 rotation, normalise) and the slab test (2 x 3 subtract-multiply)."""
BAKED_STEP_MACS = 24
"""Per sample of the baked pass, the larger of its two branches: the point (3), unit coordinates (3), voxel
index (3), then either compositing (alpha times T, 3 colour, opacity, T: 6) or the jump (box bounds 6, exits
3 subtract + 3 divide, the lattice index 2: 14), plus the loop's t (1)."""


BAKED_SHEEN_MACS = 18
"""Per occupied sample of a bundle with field.sheen: k unpacked from the texel's high bytes (3 shifts), decoded
(3 subtract, 3 divide, 3 multiply), k . d (3) and its sum with the colour (3)."""


BAKED_UNBOUNDED_RAY_MACS = 50
"""Per pixel of an unbounded baked pass: the camera ray (30) and its bins against the inner box (rayBins: the
slab test, the closest approach, the three parts of s: 20)."""
BAKED_UNBOUNDED_STEP_MACS = 83
"""Per sample of an unbounded baked pass, the larger of its two branches: s (1), the interval's two edges
(edgeAt: 6 each), the midpoint (4), its contracted grid point (sceneUnit: 20), the voxel index (3), then
either compositing (the voxel's length from its centre 10, the opacity's exponent 4, the composite 6: 20) or
the skip's speed (the interval's two ends contracted, 40, their max-norm difference 3: 43)."""
BAKED_UNBOUNDED_CHECK_MACS = 47
"""Per landing check of an unbounded skip (the reference's ``checks_per_ray``): the skip (4), the landing
sample's s, edges, midpoint, contracted grid point and voxel (40), its distance from this voxel (3)."""


def baked_cost(m: dict, spp: float, hits: float = 0.0, iterations: float | None = None, checks: float = 0.0) -> dict:
    """Per pixel of a baked bundle at ``spp`` voxel fetches per pixel, ``hits`` of them in occupied voxels: one
    texel per sample (RGBA8UI, or RGBA16UI with the voxel's sheen beside it where the bundle has field.sheen,
    whose arithmetic each occupied sample adds); no MLP. An
    unbounded march also steps outside the grid's box, fetching nothing: ``iterations`` counts those too
    (the reference's ``iterations_per_ray``; ``spp`` where None), and checks where its skips land (``checks``)."""
    sheen = hits if "sheen" in m["field"] else 0.0
    ray, step = ((BAKED_UNBOUNDED_RAY_MACS, BAKED_UNBOUNDED_STEP_MACS) if m["scene"].get("unbounded")
                 else (BAKED_RAY_MACS, BAKED_STEP_MACS))
    steps = spp if iterations is None else iterations
    macs = ray + step * steps + BAKED_SHEEN_MACS * sheen + BAKED_UNBOUNDED_CHECK_MACS * checks
    return {"fetches": spp, "macs": macs, "policy_weight_reads": 0}
