"""The room around the procedural object (``ppo-nerf make-scene --environment``).

A closed box ``ROOM_LO`` .. ``ROOM_HI`` (Blender world, +z up): the floor at z = -1 (where the
object's base slab stands), walls at x, y = +-5.5 and the ceiling at z = 5.5, all inside the
instant-ngp scene box of ``aabb_scale`` 4 (half-size 1.5 * 4 = 6). Every camera ray from inside
the room hits it, so a view of the object in the room is opaque at every pixel.

The surfaces carry a value-noise texture of five octaves (lattice periods 1 to 1/16 units, each
face its own lattice), steepened to high contrast and coloured through three independent noise
channels: detail at every scale and no repetition, so SIFT finds many features that match one way
only (a checkerboard would match itself shifted). Each face has its own brightness (floor 1,
walls 0.9 and 0.8, ceiling 0.7) and no lighting or shadow: the room's colour does not depend on
the view (a diffuse surrounding).
"""

from __future__ import annotations

import numpy as np

ROOM_LO = np.array([-5.5, -5.5, -1.0])
ROOM_HI = np.array([5.5, 5.5, 5.5])
ROOM_AABB_SCALE = 4
"""The instant-ngp ``aabb_scale`` whose box (half-size 1.5 * 4 = 6) holds the room."""

_OCTAVES = (1.0, 2.0, 4.0, 8.0, 16.0)  # lattice cells per unit
_PERSISTENCE = 0.85  # each octave's amplitude over the one before: fine detail stays strong
_CONTRAST = 4.0  # around mid-grey, clipped: blotches with sharp edges, which SIFT finds at every scale
_FACE_BRIGHTNESS = {0: 0.9, 1: 0.8, 2: 1.0}  # by the normal's axis: x walls, y walls, floor (ceiling: 0.7)
_CEILING_BRIGHTNESS = 0.7
_MASK = np.uint64(0xFFFFFFFF)


def _hash01(ix: np.ndarray, iy: np.ndarray, seed: int) -> np.ndarray:
    """A uniform value in [0, 1) per integer lattice point: a small integer hash (wrapping uint64 arithmetic)."""
    h = (ix.astype(np.int64).astype(np.uint64) * np.uint64(73856093)) ^ \
        (iy.astype(np.int64).astype(np.uint64) * np.uint64(19349663)) ^ np.uint64(seed * 83492791 + 1013904223)
    h &= _MASK
    for _ in range(3):  # xorshift-multiply rounds
        h ^= h >> np.uint64(15)
        h = (h * np.uint64(0x2C1B3C6D)) & _MASK
    h ^= h >> np.uint64(13)
    return h.astype(np.float64) / 4294967296.0


def value_noise(u: np.ndarray, v: np.ndarray, seed: int) -> np.ndarray:
    """Fractal value noise in [0, 1] at surface coordinates (u, v): bilinear, smoothstep-eased lattice
    values over ``_OCTAVES``, the amplitude times ``_PERSISTENCE`` with each doubling of frequency."""
    total = np.zeros_like(u)
    norm = 0.0
    for k, freq in enumerate(_OCTAVES):
        x, y = u * freq, v * freq
        x0, y0 = np.floor(x), np.floor(y)
        fx, fy = x - x0, y - y0
        fx, fy = fx * fx * (3 - 2 * fx), fy * fy * (3 - 2 * fy)
        s = seed * 131 + k
        v00, v10 = _hash01(x0, y0, s), _hash01(x0 + 1, y0, s)
        v01, v11 = _hash01(x0, y0 + 1, s), _hash01(x0 + 1, y0 + 1, s)
        value = (v00 * (1 - fx) + v10 * fx) * (1 - fy) + (v01 * (1 - fx) + v11 * fx) * fy
        amp = _PERSISTENCE ** k
        total += amp * value
        norm += amp
    return total / norm


def room_hit(o: np.ndarray, d: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Where rays ``o + t d`` (origins inside the room, unit directions (R, 3)) leave the room:
    ``t`` (R,) and the texture's RGB (R, 3) in [0, 1] there."""
    with np.errstate(divide="ignore", invalid="ignore"):
        t_faces = np.where(d > 0, (ROOM_HI - o) / d, np.where(d < 0, (ROOM_LO - o) / d, np.inf))
    axis = t_faces.argmin(axis=1)
    rows = np.arange(len(o))
    t = t_faces[rows, axis]
    p = o + t[:, None] * d
    positive = d[rows, axis] > 0  # the far side along that axis: +x, +y wall or the ceiling
    face = axis * 2 + positive  # 0..5: -x, +x, -y, +y, floor, ceiling
    # the two coordinates across the face
    u = np.where(axis == 0, p[:, 1], p[:, 0])
    v = np.where(axis == 2, p[:, 1], p[:, 2])
    rgb = np.zeros((len(o), 3))
    for f in range(6):
        sel = face == f
        if not sel.any():
            continue
        uu, vv = u[sel], v[sel]
        grey = value_noise(uu, vv, seed=10 * f)
        tint = np.stack([value_noise(uu + 17.3, vv - 4.1, seed=10 * f + c) for c in (1, 2, 3)], axis=1)
        # contrast around mid-grey, then a colour from the tint channels
        lum = np.clip(0.5 + _CONTRAST * (grey - 0.5), 0.05, 0.95)
        colour = lum[:, None] * (0.65 + 0.7 * tint)
        brightness = _CEILING_BRIGHTNESS if f == 5 else _FACE_BRIGHTNESS[f // 2]
        rgb[sel] = np.clip(colour * brightness, 0.0, 1.0)
    return t, rgb
