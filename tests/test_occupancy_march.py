"""The occupancy grid's C++ walk against its torch reference (samplers/occupancy_march.py), the
packed early termination against a brute-force pass, and the grid's sampler against the dense
pipeline it replaced."""

import pytest
import torch

from ppo_nerf.rays import make_ray_bundle
from ppo_nerf.rendering import terminate_early, terminate_early_packed
from ppo_nerf.samplers import occupancy_march
from ppo_nerf.samplers.bins import bin_shift, pack_dense, uniform_bins
from ppo_nerf.samplers.occupancy import OccupancyGrid, OccupancyGridConfig, OccupancyGridSampler
from ppo_nerf.space import SceneSpace

AABB = torch.tensor([[-1.5, -1.0, -0.5], [1.5, 2.0, 0.7]])  # not a cube: each axis its own scale

needs_cpp = pytest.mark.skipif(occupancy_march.EXTENSION.load() is None,
                               reason=f"C++ walk unavailable: {occupancy_march.EXTENSION.error}")


def random_rays(n: int, seed: int, inside: int = 0):
    """Rays from a sphere around the box towards points near it (some miss it, some start inside)."""
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = 4.0 * o / o.norm(dim=-1, keepdim=True)
    o[:inside] = 0.3 * torch.randn(inside, 3, generator=g)
    d = 1.5 * torch.randn(n, 3, generator=g) - o
    d = d / d.norm(dim=-1, keepdim=True)
    return make_ray_bundle(o, d, AABB)


def random_grid(resolution: int, fill: float, seed: int) -> OccupancyGrid:
    grid = OccupancyGrid(OccupancyGridConfig(resolution=resolution), SceneSpace(AABB))
    g = torch.Generator().manual_seed(seed)
    grid.binary.copy_(torch.rand(resolution ** 3, generator=g) < fill)
    return grid


@needs_cpp
@pytest.mark.parametrize("n_rays,n_bins,resolution,fill,jitter", [
    (0, 192, 16, 0.5, True), (1, 192, 16, 0.5, False), (300, 192, 32, 0.3, True),
    (257, 64, 128, 0.05, True), (513, 7, 8, 0.9, False), (100, 192, 32, 1.0, True), (100, 192, 32, 0.0, True),
])
def test_the_cpp_walk_equals_the_torch_reference_bit_for_bit(n_rays, n_bins, resolution, fill, jitter):
    r = random_rays(n_rays, seed=n_rays + n_bins, inside=n_rays // 10)
    grid = random_grid(resolution, fill, seed=resolution)
    shift = bin_shift(r, jitter)
    ref = occupancy_march.march_reference(r, n_bins, shift, grid)
    ray_idx, bin_idx, t0, t1 = occupancy_march.EXTENSION.module.march(
        r.origins, r.directions, r.near, r.far, shift, grid.binary, grid.space.aabb, resolution, n_bins)
    assert torch.equal(ray_idx, ref.ray_indices)
    assert torch.equal(bin_idx, ref.extras["bin_index"])
    assert torch.equal(t0, ref.t_starts) and torch.equal(t1, ref.t_ends)
    if 0 < fill < 1 and n_rays > 100:
        assert 0 < len(ref) < n_rays * n_bins  # the grid culled some candidates and kept some


def test_march_draws_the_reference_jitter_so_a_seed_gives_the_same_samples():
    r = random_rays(200, seed=3)
    grid = random_grid(32, 0.4, seed=1)
    torch.manual_seed(7)
    fast = occupancy_march.march(r, 192, True, grid)
    torch.manual_seed(7)
    ref = occupancy_march.march_reference(r, 192, bin_shift(r, True), grid)
    assert torch.equal(fast.t_starts, ref.t_starts) and torch.equal(fast.ray_indices, ref.ray_indices)


def test_march_takes_the_reference_on_unbounded_rays():
    space = SceneSpace(AABB, unbounded=True)
    o = torch.zeros(5, 3)
    d = torch.nn.functional.normalize(torch.randn(5, 3), dim=-1)
    r = space.ray_bundle(o, d)
    assert not occupancy_march.fast_path_applies(r)
    grid = OccupancyGrid(OccupancyGridConfig(resolution=16), space)
    s = occupancy_march.march(r, 64, False, grid)
    assert len(s) == 5 * 64  # an all-occupied grid keeps every candidate


def _slab(x):
    """A dense slab across the box: rays through it turn opaque part-way."""
    return torch.where(x[:, 0].abs() < 0.4, torch.full_like(x[:, 0], 80.0), torch.full_like(x[:, 0], 0.5))


@pytest.mark.parametrize("threshold", [1e-4, 1e-2, 0.5])
def test_packed_early_termination_keeps_what_one_pass_over_every_candidate_keeps(threshold):
    """The rounds (front to back, dead rays no longer evaluated) against a brute-force pass: each
    candidate's transmittance in front of it, over all of its ray's candidates, at least ``threshold``."""
    r = random_rays(400, seed=11, inside=30)
    grid = random_grid(32, 0.6, seed=2)
    starts, ends = uniform_bins(r, 192, True)
    keep, _ = grid.along(r, starts, ends, with_alpha=False)
    candidates = pack_dense(starts, ends, keep)
    asked = []

    def density(x):
        asked.append(len(x))
        return _slab(x)

    visible = terminate_early_packed(r, candidates, density, threshold, 192)
    sigma_delta = (_slab(candidates.positions(r)) * (candidates.t_ends - candidates.t_starts)).double()
    brute = torch.empty_like(sigma_delta)
    for ray in range(len(r)):  # a plain loop per ray, nothing shared with the rounds
        on = candidates.ray_indices == ray
        brute[on] = torch.cumsum(sigma_delta[on], 0) - sigma_delta[on]
    assert torch.equal(visible, torch.exp(-brute) >= threshold)
    assert 0 < int(visible.sum()) < len(candidates)  # the slab stopped some rays
    assert sum(asked) < len(candidates)  # and what lies behind it was never evaluated
    dense = terminate_early(r, starts, ends, keep, _slab, threshold)  # the dense layout's wrapper
    assert torch.equal(pack_dense(starts, ends, dense).t_starts, candidates.select(visible).t_starts)


def test_the_grid_sampler_on_the_walk_equals_the_dense_pipeline():
    cfg = OccupancyGridConfig(resolution=32)
    grid = random_grid(32, 0.5, seed=4)
    sampler = OccupancyGridSampler(cfg, grid).train()
    r = random_rays(300, seed=5)
    torch.manual_seed(0)
    got = sampler.sample(r, density_fn=_slab)
    torch.manual_seed(0)
    starts, ends = uniform_bins(r, 192, True)
    keep, _ = grid.along(r, starts, ends, with_alpha=False)
    want = pack_dense(starts, ends, terminate_early(r, starts, ends, keep, _slab, cfg.early_termination))
    assert torch.equal(got.ray_indices, want.ray_indices) and torch.equal(got.t_ends, want.t_ends)


def test_without_the_cpp_walk_the_reference_runs(monkeypatch):
    """No compiler (or PPO_NERF_NO_CPP): the reference's samples, and no error."""
    from ppo_nerf import native

    monkeypatch.setenv("PPO_NERF_NO_CPP", "1")
    monkeypatch.setattr(occupancy_march, "EXTENSION", native.Extension("occupancy_march", occupancy_march.EXTENSION.source))
    r = random_rays(50, seed=9)
    grid = random_grid(16, 0.5, seed=3)
    assert not occupancy_march.fast_path_applies(r)
    got = occupancy_march.march(r, 192, False, grid)
    want = occupancy_march.march_reference(r, 192, bin_shift(r, False), grid)
    assert torch.equal(got.t_starts, want.t_starts) and torch.equal(got.ray_indices, want.ray_indices)
    assert occupancy_march.EXTENSION.error == "disabled by PPO_NERF_NO_CPP"
