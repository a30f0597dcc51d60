"""Ray bundles and packed ray samples: the vocabulary shared by samplers, fields and the renderer."""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Optional

import torch


@dataclass
class RayBundle:
    """A batch of camera rays, each clipped to its segment inside the scene box."""

    origins: torch.Tensor  # (R, 3)
    directions: torch.Tensor  # (R, 3) unit length
    near: torch.Tensor  # (R,) entry distance into the scene box (0 where the camera is inside it)
    far: torch.Tensor  # (R,) exit distance; far <= near where the ray misses the box
    # Unbounded scenes (space.py) only: the segment through the inner box and the box's half-size;
    # near and far are then the camera's near plane and the far plane.
    t_in: Optional[torch.Tensor] = None  # (R,)
    t_out: Optional[torch.Tensor] = None  # (R,)
    scale: Optional[float] = None
    # The training image of each ray, for the field's appearance embedding (engine/pixels.py sets it);
    # None for rays of no training image (held-out views, renders), which get the mean code.
    camera_indices: Optional[torch.Tensor] = None  # (R,) long

    def __len__(self) -> int:
        return self.origins.shape[0]

    @property
    def unbounded(self) -> bool:
        return self.t_in is not None

    def __getitem__(self, index) -> "RayBundle":
        inner = (self.t_in[index], self.t_out[index]) if self.unbounded else (None, None)
        cams = None if self.camera_indices is None else self.camera_indices[index]
        return RayBundle(self.origins[index], self.directions[index], self.near[index], self.far[index],
                         *inner, self.scale, cams)

    def to(self, device) -> "RayBundle":
        inner = (self.t_in.to(device), self.t_out.to(device)) if self.unbounded else (None, None)
        cams = None if self.camera_indices is None else self.camera_indices.to(device)
        return RayBundle(self.origins.to(device), self.directions.to(device), self.near.to(device),
                         self.far.to(device), *inner, self.scale, cams)

    def cat(self, other: "RayBundle") -> "RayBundle":
        """These rays, then ``other``'s (of the same scene: both bounded or both unbounded)."""
        def both(a, b):
            return None if a is None or b is None else torch.cat([a, b])
        return RayBundle(both(self.origins, other.origins), both(self.directions, other.directions),
                         both(self.near, other.near), both(self.far, other.far), both(self.t_in, other.t_in),
                         both(self.t_out, other.t_out), self.scale, both(self.camera_indices, other.camera_indices))

    def midpoints(self, t_starts: torch.Tensor, t_ends: torch.Tensor) -> torch.Tensor:
        """World points at the middle of dense intervals: t_starts, t_ends (R, K) -> (R, K, 3)."""
        return points_along(self.origins[:, None, :], self.directions[:, None, :], 0.5 * (t_starts + t_ends))


def points_along(origins: torch.Tensor, directions: torch.Tensor, t: torch.Tensor) -> torch.Tensor:
    """origins + t * directions: origins, directions (..., 3), t (...) -> (..., 3)."""
    return origins + directions * t[..., None]


@dataclass
class RaySamples:
    """Packed samples: all rays' intervals concatenated, sorted by ray, then by distance.

    ``extras`` carries sampler-specific tensors (for example the PPO sampler's bin indices).
    """

    ray_indices: torch.Tensor  # (S,) long, which ray each sample belongs to
    t_starts: torch.Tensor  # (S,)
    t_ends: torch.Tensor  # (S,)
    n_rays: int
    extras: dict = field(default_factory=dict)

    def __len__(self) -> int:
        return self.ray_indices.shape[0]

    def select(self, keep: torch.Tensor) -> "RaySamples":
        """The samples where ``keep`` (S,) bool is True, still sorted; each extra (S, ...) indexed alike."""
        idx = keep.nonzero(as_tuple=True)[0]
        return RaySamples(self.ray_indices[idx], self.t_starts[idx], self.t_ends[idx], self.n_rays,
                          extras={k: v[idx] for k, v in self.extras.items()})

    def positions(self, rays: RayBundle) -> torch.Tensor:
        """Interval midpoints in world space, (S, 3)."""
        t_mid = 0.5 * (self.t_starts + self.t_ends)
        return points_along(rays.origins[self.ray_indices], rays.directions[self.ray_indices], t_mid)


def intersect_aabb(origins: torch.Tensor, directions: torch.Tensor, aabb: torch.Tensor,
                   min_near: float = 0.0) -> tuple[torch.Tensor, torch.Tensor]:
    """Slab test of rays against an axis-aligned box.

    origins, directions: (R, 3); aabb: (2, 3) min/max corners. Returns near, far (R,); far <= near on a miss.
    """
    inv = 1.0 / torch.where(directions.abs() < 1e-12, torch.full_like(directions, 1e-12), directions)
    t0 = (aabb[0] - origins) * inv
    t1 = (aabb[1] - origins) * inv
    near = torch.minimum(t0, t1).amax(dim=-1).clamp_min(min_near)
    far = torch.maximum(t0, t1).amin(dim=-1)
    far = torch.maximum(far, near)  # a miss becomes an empty segment
    return near, far




def make_ray_bundle(origins: torch.Tensor, directions: torch.Tensor, aabb: torch.Tensor,
                    min_near: float = 0.0) -> RayBundle:
    """Rays clipped to a bounded scene's box (``space.SceneSpace.ray_bundle`` for either kind of scene)."""
    near, far = intersect_aabb(origins, directions, aabb.to(origins), min_near)
    return RayBundle(origins, directions, near, far)
