"""The unbounded parametrisation (space.py): contraction, the grids' coordinates, the rays' layout."""

import torch

from ppo_nerf.rays import make_ray_bundle
from ppo_nerf.samplers.occupancy import OccupancyGridConfig, OccupancyGrid
from ppo_nerf.samplers.bins import uniform_bins
from ppo_nerf.space import FAR_PLANE, SceneSpace, contract, contracted_span, uncontract

BOX = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])


def _rays(n=64, seed=0, radius=4.0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = radius * o / o.norm(dim=-1, keepdim=True)
    d = -o + 1.5 * torch.randn(n, 3, generator=g)  # roughly towards the box, some missing it
    return o, d / d.norm(dim=-1, keepdim=True)


def test_contraction_round_trip_and_range():
    x = torch.randn(5000, 3, dtype=torch.float64) * torch.logspace(-2, 3, 5000, dtype=torch.float64)[:, None]
    y = contract(x)
    assert y.abs().amax() < 2.0
    assert torch.allclose(uncontract(y), x, rtol=1e-6, atol=1e-9)
    inside = x.abs().amax(-1) <= 1
    assert torch.equal(y[inside], x[inside])  # the inner box is left as it is


def test_contraction_is_continuous_at_the_box():
    x = torch.tensor([[1.0, 0.3, -0.2]], dtype=torch.float64)
    eps = 1e-6
    assert torch.allclose(contract(x * (1 + eps)), contract(x), atol=1e-5)


def test_unit_coordinates_round_trip():
    space = SceneSpace(BOX, unbounded=True)
    u = torch.rand(1000, 3) * 0.98 + 0.01
    assert torch.allclose(space.to_unit(space.from_unit(u)), u, atol=1e-5)
    assert torch.allclose(space.to_unit(torch.zeros(1, 3)), torch.full((1, 3), 0.5))
    corner = space.to_unit(BOX[1:2])  # the inner box fills the middle half of the grid
    assert torch.allclose(corner, torch.full((1, 3), 0.75))
    bounded = SceneSpace(BOX)
    assert torch.allclose(bounded.to_unit(BOX[1:2]), torch.ones(1, 3))


def test_bounded_space_keeps_the_box_rays():
    o, d = _rays()
    a = SceneSpace(BOX).ray_bundle(o, d)
    b = make_ray_bundle(o, d, BOX)
    assert torch.equal(a.near, b.near) and torch.equal(a.far, b.far) and not a.unbounded


def test_a_ray_that_leaves_the_box_reaches_the_background():
    o, d = _rays()
    rays = SceneSpace(BOX, unbounded=True).ray_bundle(o, d)
    starts, ends = uniform_bins(rays, 192, jitter=False)
    half = 1.5
    # the last interval ends at the far plane, far beyond the box and any room around it
    assert torch.allclose(ends[:, -1], rays.near + FAR_PLANE * half, rtol=1e-3)  # float32 near s = 1
    mid = rays.midpoints(starts, ends)
    beyond = (mid.abs().amax(-1) > 10 * half).sum(1)
    assert (beyond > 0).all()
    # contiguous, ordered, no gaps: every distance from the camera to the far plane is covered once
    assert torch.allclose(starts[:, 1:], ends[:, :-1], rtol=1e-5, atol=1e-5)
    assert (ends >= starts).all()


def test_intervals_inside_the_box_are_equal_and_grow_outside():
    o = torch.tensor([[0.0, -4.0, 0.0]])
    d = torch.tensor([[0.0, 1.0, 0.0]])
    rays = SceneSpace(BOX, unbounded=True).ray_bundle(o, d)
    assert torch.allclose(rays.t_in, torch.tensor([2.5])) and torch.allclose(rays.t_out, torch.tensor([5.5]))
    starts, ends = uniform_bins(rays, 192, jitter=False)
    length = ends - starts
    mid = 0.5 * (starts + ends)
    assert int(((mid > 2.5) & (mid < 5.5)).sum()) in (105, 106, 107)  # 2 of a span of 3.62: 106 of 192
    inside = (mid > 2.5 + 0.1) & (mid < 5.5 - 0.1)  # not the two that straddle the box's faces
    assert torch.allclose(length[inside], length[inside].mean(), rtol=1e-3)
    after = mid > 5.5
    assert (length[after][1:] >= length[after][:-1] - 1e-6).all()
    # the share: the span is before + inside + after in the 1 - 1/(1 + u) measure
    u_before = 2.5 / 1.5
    expected = u_before / (1 + u_before) + 2.0 + 1 - 1 / (1 + (FAR_PLANE * 1.5 - 5.5) / 1.5)
    assert torch.allclose(contracted_span(rays), torch.tensor([expected]), rtol=1e-5)


def test_a_ray_that_misses_the_box_gets_its_closest_approach():
    o = torch.tensor([[3.0, -4.0, 0.0]])
    d = torch.tensor([[0.0, 1.0, 0.0]])
    rays = SceneSpace(BOX, unbounded=True).ray_bundle(o, d)
    assert torch.allclose(rays.t_in, torch.tensor([4.0])) and torch.allclose(rays.t_out, rays.t_in)
    starts, ends = uniform_bins(rays, 192, jitter=True)
    assert (ends > starts).sum() > 150


def test_grid_cells_cover_contracted_space():
    space_grid = OccupancyGrid(OccupancyGridConfig(resolution=16), SceneSpace(BOX, unbounded=True))
    far = torch.tensor([[100.0, 0.0, 0.0], [-1e4, 3.0, 2.0]])
    cells = space_grid.cell_index(far)
    r = 16
    assert int(cells[0] // (r * r)) == r - 1 and int(cells[1] // (r * r)) == 0
    # a fresh grid's jittered cell centres come back to their own cells
    idx = torch.arange(r ** 3)
    assert torch.equal(space_grid.cell_index(space_grid._cell_centres_jittered(idx)), idx)
