"""Which occupancy-grid cells a set of cameras sees (instant-ngp's ``mark_untrained_density_grid``,
nerfacc's ``mark_invisible_cells``).

A training ray only passes through cells inside its camera's frustum, so the density of a cell that
no training camera sees is never supervised: whatever the hash grid's collisions leave there stays,
and a novel view (a held-out photo, the web viewer) that looks into such a cell renders it as a
floater. The grid marks those cells empty for good (``OccupancyGrid.mark_unseen``).

The test is conservative: a cell counts as seen where the sphere around it (through its farthest
corner) may reach into an image: the sphere's centre within the image's bounds (undistorted, where
the lens has a distortion) widened by a bound on how far the sphere's points project from the
centre. So a cell is marked unseen only where no part of it can be in any camera's view.
"""

from __future__ import annotations

import torch

from ppo_nerf.data.cameras import Cameras, undistort
from ppo_nerf.samplers.occupancy import cell_ijk
from ppo_nerf.space import SceneSpace


def cell_centres(space: SceneSpace, resolution: int, idx: torch.Tensor) -> torch.Tensor:
    """World centres (N, 3) of the cells ``idx`` (N,) of a ``resolution``^3 grid over ``space``."""
    return space.from_unit((cell_ijk(idx, resolution) + 0.5) / resolution)


def cell_radii(space: SceneSpace, resolution: int, idx: torch.Tensor) -> torch.Tensor:
    """World distance (N,) from each cell's centre to its farthest corner. In an unbounded scene's
    outer shell the cells grow with the distance, and the outermost reach far: their corners on
    the grid's edge are taken just inside it, where ``from_unit`` is finite."""
    r = resolution
    ijk = cell_ijk(idx, r)
    centre = space.from_unit((ijk + 0.5) / r)
    radius = torch.zeros(len(idx), dtype=centre.dtype, device=centre.device)
    for corner in range(8):
        offset = torch.tensor([(corner >> 2) & 1, (corner >> 1) & 1, corner & 1],
                              dtype=ijk.dtype, device=ijk.device)
        u = ((ijk + offset) / r).clamp(0.0, 1.0 - 1e-6)
        radius = torch.maximum(radius, (space.from_unit(u) - centre).norm(dim=-1))
    return radius


def image_extent(cameras: Cameras, index: int, samples: int = 64) -> tuple[float, float, float, float]:
    """The bounds (x_min, x_max, y_min, y_max) of camera ``index``'s image in normalised coordinates
    (x / z right, y / z down): its edges undistorted where it has a lens distortion (a barrel
    distortion's image reaches beyond the pinhole's rectangle), at ``samples`` points a side."""
    w, h = cameras.size(index)
    t = torch.linspace(0.0, 1.0, samples, dtype=torch.float64)
    zeros, ones = torch.zeros_like(t), torch.ones_like(t)
    edge = torch.cat([torch.stack([t * w, zeros], -1), torch.stack([t * w, ones * h], -1),
                      torch.stack([zeros, t * h], -1), torch.stack([ones * w, t * h], -1)])  # (4 S, 2) pixels
    fx, fy, cx, cy = (float(v[index]) for v in (cameras.fx, cameras.fy, cameras.cx, cameras.cy))
    xy = torch.stack([(edge[:, 0] - cx) / fx, (edge[:, 1] - cy) / fy], -1)
    if cameras.distortion is not None and bool((cameras.distortion[index] != 0).any()):
        xy = undistort(xy, cameras.distortion[index].double().cpu().expand(len(xy), 4))
    return float(xy[:, 0].min()), float(xy[:, 0].max()), float(xy[:, 1].min()), float(xy[:, 1].max())


def spheres_seen(centres: torch.Tensor, radii: torch.Tensor, cameras: Cameras) -> torch.Tensor:
    """How many of ``cameras`` may see part of each sphere (N, 3), (N,) -> (N,) int32: those it is in
    front of (or around) and whose image, widened by the bound on its projection, holds its centre's."""
    seen = torch.zeros(len(centres), dtype=torch.int32, device=centres.device)
    c2w = cameras.c2w.to(centres)
    for i in range(len(cameras)):
        rot, eye = c2w[i, :3, :3], c2w[i, :3, 3]
        p = (centres - eye) @ rot  # (N, 3) in the camera's frame (OpenGL: it looks down -z, y up)
        depth = -p[:, 2]
        ahead = depth > radii  # the whole sphere in front of the camera
        safe = torch.where(ahead, depth, torch.ones_like(depth))
        x, y = p[:, 0] / safe, -p[:, 1] / safe  # normalised image coordinates, y down
        # A point c + d of the sphere (|d| <= r) projects within r (z + |x_c|) / (z (z - r)) of the
        # centre along x (the derivative of x / z, bounded over the sphere), and so along y.
        near = radii / (safe - radii).clamp_min(1e-9)
        x_min, x_max, y_min, y_max = image_extent(cameras, i)
        mx, my = near * (1 + x.abs()), near * (1 + y.abs())
        inside = (x >= x_min - mx) & (x <= x_max + mx) & (y >= y_min - my) & (y <= y_max + my)
        seen += torch.where(ahead, inside, depth > -radii).int()  # a sphere around the camera's plane: seen
    return seen


@torch.no_grad()
def cells_seen(space: SceneSpace, resolution: int, cameras: Cameras, chunk: int = 1 << 18) -> torch.Tensor:
    """(resolution^3,) int32: how many of ``cameras`` see part of each cell of the grid over
    ``space``, on the device of ``space``'s box."""
    n = resolution ** 3
    dev = space.aabb.device
    seen = torch.empty(n, dtype=torch.int32, device=dev)
    for start in range(0, n, chunk):
        idx = torch.arange(start, min(start + chunk, n), device=dev)
        seen[idx] = spheres_seen(cell_centres(space, resolution, idx), cell_radii(space, resolution, idx), cameras)
    return seen
