"""Sparse depth maps from structure from motion: for each registered photo, the distance to every 3D
point COLMAP saw in it, written at the pixel it was seen, for the depth loss (losses.line_of_sight_loss).

Few photos from far apart do not pin a field's geometry down: each photo can be painted on floaters
of its own in front of its camera (docs/captures.md, buddha). The points COLMAP triangulated from
several photos can: a photo's point at distance D says the ray there is empty before D and stops at
D (DS-NeRF, nerfstudio's depth-nerfacto).

Format (the one ``make-scene`` writes for its true depth maps): ``depth/NAME.png``, 16-bit grey, the
distance along the pixel's unit ray ``value / depth_scale`` in world units, 0 where nothing is known;
``transforms.json`` names each frame's file in ``depth_file_path`` and the scale in ``depth_scale``.
A sparse map is up to ``SUBPIXELS`` times the copy's size in each direction (``subpixels``): a point
seen at a silhouette must keep its ray, and half a pixel of a small copy off it a ray can pass beside
the object (measured on buddha at 480 px: 18.7 dB against 19.3 with the points' own rays). The loader reads a map of k times its image's
size as k x k positions per pixel (data/dataset.py).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from ppo_nerf.data.images import write_png

SUBPIXELS = 4
"""Most depth-map pixels per image pixel along each side (the points' positions to a quarter pixel)."""

MAP_SIDE = 2048
"""Largest long side of a depth map: large copies get fewer subpixels (their pixels are small already)."""

MAX_ERROR_PX = 2.0
"""Points with a larger mean reprojection error are left out (COLMAP's own filter keeps up to 4)."""


def depth_scale(distances: list[np.ndarray]) -> float:
    """The 16-bit scale: 0.2 mm steps (5000 per unit, as make-scene) unless the farthest point needs
    coarser ones to fit below 65535."""
    far = max((float(d.max()) for d in distances if len(d)), default=1.0)
    return float(min(5000.0, np.floor(65535.0 / (far * 1.001))))


def subpixels(size: tuple[int, int]) -> int:
    """Depth-map pixels per image pixel for a copy of ``size``: 4 up to 512 px, 1 from 2048 px."""
    return max(1, min(SUBPIXELS, MAP_SIDE // max(size)))


def depth_map(xy: np.ndarray, distance: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """(H, W) float32 map of the points (n, 2) seen at pixel positions ``xy`` (COLMAP's convention,
    pixel centres at +0.5, in the map's pixels), the nearest one where two fall in one pixel; 0 elsewhere."""
    w, h = size
    out = np.full((h, w), np.inf, dtype=np.float32)
    col = np.clip(np.floor(xy[:, 0]).astype(np.int64), 0, w - 1)
    row = np.clip(np.floor(xy[:, 1]).astype(np.int64), 0, h - 1)
    np.minimum.at(out, (row, col), distance.astype(np.float32))
    out[np.isinf(out)] = 0.0
    return out


def write_depth_maps(folder: Path, names: list[str], observations: list[np.ndarray], colmap_sizes: list[tuple[int, int]],
                     copy_sizes: list[tuple[int, int]], centres: np.ndarray, colmap_to_world: np.ndarray) -> float:
    """``folder/depth/NAME.png`` for each image ``names[i]`` from its observations (n, 5): pixel x, y in
    the image COLMAP saw (``colmap_sizes[i]``) and the point's x, y, z in COLMAP's world. ``centres``
    (N, 3): the cameras in the world of the poses, which ``colmap_to_world`` (4x4) maps COLMAP's
    world to. Returns the depth scale written."""
    distances, pixels = [], []
    for obs, (cw, ch), (w, h), c in zip(observations, colmap_sizes, copy_sizes, centres):
        world = obs[:, 2:5] @ colmap_to_world[:3, :3].T + colmap_to_world[:3, 3]  # (n, 3)
        distances.append(np.linalg.norm(world - c, axis=1))
        pixels.append(obs[:, :2] * np.array([w / cw, h / ch]) * subpixels((w, h)))
    scale = depth_scale(distances)
    (folder / "depth").mkdir(parents=True, exist_ok=True)
    for name, xy, d, size in zip(names, pixels, distances, copy_sizes):
        k = subpixels(size)
        values = np.round(depth_map(xy, d, (size[0] * k, size[1] * k)) * scale)
        write_png(folder / "depth" / f"{Path(name).stem}.png", np.clip(values, 0, 65535).astype(np.uint16))
    return scale
