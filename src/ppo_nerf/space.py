"""Where a scene lives: a bounded box, or an unbounded scene around an inner box (mip-NeRF 360).

Bounded (Blender, ``aabb_scale`` 1): the rays are clipped to the box, their 192 intervals are
equal, and the hash grid and the occupancy grid cover the box.

Unbounded (``aabb_scale`` > 1, a real capture, ``make-scene --environment``): the box is the inner
region of mip-NeRF 360's contraction (Barron et al. 2022, Eq. 10) in the max norm (nerfstudio's
``SceneContraction(order=inf)``): with x_n the point in units of the box (the box is [-1, 1]^3),

    contract(x_n) = x_n                          where |x_n|_inf <= 1
                    (2 - 1 / |x_n|) x_n / |x_n|  elsewhere (|.| the max norm)

so all of space fits in the cube [-2, 2]^3, where the hash grid and the occupancy grid live: the
inner box at full resolution in its middle half, the far background in a thin outer shell.

The rays then run from the camera to ``FAR_PLANE`` box half-sizes, and the 192 intervals are laid
out at equal steps of a closed-form stand-in for the distance travelled in contracted space:
linear inside the box, and ``1 - 1 / (1 + u)`` for the distance ``u`` (in half-sizes) before
entering it or after leaving it, so the steps grow as the square of the distance, as the
contraction shrinks space (instant-ngp's cone marching grows them linearly). A ray from a camera
at radius 4 (2.7 half-sizes of the box [-1.5, 1.5]^3) through the centre spends 106 of its 192
intervals inside the box. The WebGL viewer does the same
sums (web/static/glsl.js).
"""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ppo_nerf.rays import RayBundle, intersect_aabb, make_ray_bundle

FAR_PLANE = 1000.0
"""Where unbounded rays end, in half-sizes of the inner box from the camera: contracted, 1/1000 of
the shell's width from the outer edge."""


def contract(x: torch.Tensor) -> torch.Tensor:
    """mip-NeRF 360's contraction in the max norm: points in box units (..., 3) -> [-2, 2]^3."""
    n = x.abs().amax(dim=-1, keepdim=True)
    return torch.where(n <= 1.0, x, (2.0 - 1.0 / n.clamp_min(1.0)) * x / n.clamp_min(1.0))


def uncontract(y: torch.Tensor) -> torch.Tensor:
    """The inverse of ``contract`` on the open cube (-2, 2)^3: (..., 3) -> box units."""
    m = y.abs().amax(dim=-1, keepdim=True)
    outside = m > 1.0
    m = m.clamp(1.0, 2.0 - 1e-6)
    return torch.where(outside, y / (m * (2.0 - m)), y)


@dataclass
class SceneSpace:
    """A scene's box and whether space beyond it is contracted (module docstring)."""

    aabb: torch.Tensor
    """(2, 3) min and max corners: the scene box, or the inner box of an unbounded scene."""
    unbounded: bool = False
    """Contract the space beyond the box and march rays out to ``FAR_PLANE``."""

    @property
    def centre(self) -> torch.Tensor:
        return 0.5 * (self.aabb[0] + self.aabb[1])

    @property
    def half(self) -> torch.Tensor:
        """Half the box's largest side: the contraction's unit (a cube around non-cubic boxes)."""
        return 0.5 * (self.aabb[1] - self.aabb[0]).max()

    @property
    def diagonal(self) -> float:
        """Length of the box's diagonal (the occupancy grid's step: it over the number of bins)."""
        return float((self.aabb[1] - self.aabb[0]).norm())

    def normalize(self, x: torch.Tensor) -> torch.Tensor:
        """World points (..., 3) in units of the box: its centre at 0, its largest side [-1, 1]."""
        return (x - self.centre) / self.half

    def to_unit(self, x: torch.Tensor) -> torch.Tensor:
        """World points (N, 3) -> the grids' coordinates in [0, 1]^3 (clamped)."""
        if not self.unbounded:
            return ((x - self.aabb[0]) / (self.aabb[1] - self.aabb[0])).clamp(0.0, 1.0)
        return ((contract(self.normalize(x)) + 2.0) / 4.0).clamp(0.0, 1.0)

    def from_unit(self, u: torch.Tensor) -> torch.Tensor:
        """The grids' coordinates (N, 3) in [0, 1)^3 -> world points (the inverse of ``to_unit``)."""
        if not self.unbounded:
            return self.aabb[0] + u * (self.aabb[1] - self.aabb[0])
        return self.centre + self.half * uncontract(4.0 * u - 2.0)

    def stretch(self, x: torch.Tensor) -> torch.Tensor:
        """How much longer a world step is than the same step at the box's scale, at points (N, 3):
        1 inside the box, |x_n|^2 beyond it (the contraction's radial derivative is 1 / |x_n|^2)."""
        if not self.unbounded:
            return torch.ones(x.shape[0], dtype=x.dtype, device=x.device)
        n = self.normalize(x).abs().amax(dim=-1)
        return n.clamp_min(1.0) ** 2

    def ray_bundle(self, origins: torch.Tensor, directions: torch.Tensor, min_near: float = 0.0) -> RayBundle:
        """Rays (R, 3) with their segments: clipped to the box, or out to the far plane with the
        segment through the inner box (its closest approach where a ray misses it)."""
        aabb = self.aabb.to(origins)
        if not self.unbounded:
            return make_ray_bundle(origins, directions, aabb, min_near)
        near, far = intersect_aabb(origins, directions, aabb, min_near)
        half = float(self.half)
        t_near = torch.full_like(near, min_near)
        t_far = t_near + FAR_PLANE * half
        hit = far > near
        closest = ((self.centre.to(origins) - origins) * directions).sum(-1).clamp(min_near, None)
        t_in = torch.where(hit, near, torch.minimum(closest, t_far))
        t_out = torch.where(hit, far, t_in)
        return RayBundle(origins, directions, t_near, t_far, t_in=t_in, t_out=t_out, scale=half)


def contracted_edges(rays: RayBundle, s: torch.Tensor) -> torch.Tensor:
    """Distances along unbounded rays at positions ``s`` (R, K) of the contracted layout, each in
    [0, span] (``contracted_span``): before the box, through it, after it (module docstring)."""
    h = rays.scale
    before = (rays.t_in - rays.near) / h
    s_before = (before / (1.0 + before))[:, None]  # (R, 1)
    s_inside = ((rays.t_out - rays.t_in) / h)[:, None]
    back = (s_before - s).clamp(0.0, 1.0 - 1e-7)  # how far before the box, in the 1 - 1/(1+u) measure
    ahead = (s - s_before - s_inside).clamp(0.0, 1.0 - 1e-7)
    t = torch.where(s < s_before, rays.t_in[:, None] - h * back / (1.0 - back),
                    torch.where(s <= s_before + s_inside, rays.t_in[:, None] + h * (s - s_before),
                                rays.t_out[:, None] + h * ahead / (1.0 - ahead)))
    return torch.minimum(torch.maximum(t, rays.near[:, None]), rays.far[:, None])


def contracted_position(rays: RayBundle, t: torch.Tensor) -> torch.Tensor:
    """The inverse of ``contracted_edges``: distances (R, K) along unbounded rays -> their positions
    in the contracted layout's measure, in [0, span]."""
    h = rays.scale
    before = (rays.t_in - rays.near) / h
    s_before = (before / (1.0 + before))[:, None]  # (R, 1)
    s_inside = ((rays.t_out - rays.t_in) / h)[:, None]
    back = ((rays.t_in[:, None] - t) / h).clamp_min(0.0)  # how far before the box, in half-sizes
    ahead = ((t - rays.t_out[:, None]) / h).clamp_min(0.0)
    inside = ((t - rays.t_in[:, None]) / h).clamp(min=0.0).minimum(s_inside)
    return torch.where(back > 0, s_before - back / (1.0 + back), s_before + inside + ahead / (1.0 + ahead))


def contracted_span(rays: RayBundle) -> torch.Tensor:
    """The length (R,) of each unbounded ray in the contracted layout's measure."""
    before = (rays.t_in - rays.near) / rays.scale
    after = (rays.far - rays.t_out) / rays.scale
    return before / (1.0 + before) + (rays.t_out - rays.t_in) / rays.scale + after / (1.0 + after)
