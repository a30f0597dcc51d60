import torch

from ppo_nerf.rays import make_ray_bundle
from ppo_nerf.samplers.hierarchical import HierarchicalSampler, HierarchicalSamplerConfig, sample_pdf
from ppo_nerf.samplers.occupancy import OccupancyGrid, OccupancyGridConfig, OccupancyGridSampler
from ppo_nerf.samplers.uniform import UniformSampler, UniformSamplerConfig
from ppo_nerf.space import SceneSpace

AABB = torch.tensor([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]])


def grid_sampler(cfg: OccupancyGridConfig) -> OccupancyGridSampler:
    return OccupancyGridSampler(cfg, OccupancyGrid(cfg, SceneSpace(AABB)))


def rays(n=64, seed=0):
    g = torch.Generator().manual_seed(seed)
    o = torch.randn(n, 3, generator=g)
    o = 4.0 * o / o.norm(dim=-1, keepdim=True)
    target = 0.2 * torch.randn(n, 3, generator=g)
    d = target - o
    d = d / d.norm(dim=-1, keepdim=True)
    return make_ray_bundle(o, d, AABB)


def test_uniform_sampler_covers_segment_with_192_bins():
    r = rays()
    s = UniformSampler(UniformSamplerConfig()).eval().sample(r)
    assert len(s) == 192 * len(r)
    per_ray = torch.bincount(s.ray_indices, minlength=len(r))
    assert (per_ray == 192).all()
    first = s.t_starts.view(len(r), 192)[:, 0]
    last = s.t_ends.view(len(r), 192)[:, -1]
    assert torch.allclose(first, r.near) and torch.allclose(last, r.far, atol=1e-5)
    assert (s.extras["bin_index"].view(len(r), 192) == torch.arange(192)).all()


def test_uniform_sampler_training_jitter_stays_in_segment():
    r = rays()
    s = UniformSampler(UniformSamplerConfig()).train().sample(r)
    assert (s.t_starts >= r.near[s.ray_indices] - 1e-6).all()
    assert (s.t_ends <= r.far[s.ray_indices] + 1e-6).all()
    assert (s.t_ends > s.t_starts).all()


def test_occupancy_grid_skips_an_empty_scene_entirely():
    sampler = grid_sampler(OccupancyGridConfig(resolution=32, warmup_steps=0))
    grid = sampler.grid
    empty = lambda x: torch.zeros(x.shape[0])  # noqa: E731
    for step in range(0, 16 * 10, 16):
        grid.update(step, empty)
    assert not grid.binary.any()
    s = sampler.eval().sample(rays(), density_fn=empty)
    assert len(s) == 0


def test_occupancy_grid_keeps_a_sphere_and_terminates_early():
    def sphere(x):
        return torch.where(x.norm(dim=-1) < 0.7, torch.full_like(x[:, 0], 500.0), torch.zeros_like(x[:, 0]))

    sampler = grid_sampler(OccupancyGridConfig(resolution=32))
    grid = sampler.grid
    for step in range(0, 64, 16):
        grid.update(step, sphere)
    occ = grid.binary.view(32, 32, 32)
    assert occ[16, 16, 16] and not occ[0, 0, 0]
    assert 0.02 < grid.binary.float().mean() < 0.2
    r = rays(256)
    s = sampler.eval().sample(r, density_fn=sphere)
    # Rays through the dense sphere stop within a few samples of its surface.
    per_ray = torch.bincount(s.ray_indices, minlength=len(r)).float()
    assert per_ray.max() < 40 and per_ray.mean() > 0


def test_sample_pdf_concentrates_on_heavy_bin():
    edges = torch.linspace(0, 1, 11).expand(2, 11).contiguous()
    w = torch.zeros(2, 10)
    w[:, 7] = 1.0
    t = sample_pdf(edges, w, 100, deterministic=True)
    inside = ((t >= 0.7) & (t <= 0.8)).float().mean()
    assert inside > 0.95
    assert (t[:, 1:] >= t[:, :-1]).all()


def test_hierarchical_fine_samples_are_sorted_intervals():
    sampler = HierarchicalSampler(HierarchicalSamplerConfig(n_coarse=16, n_fine=32)).train()
    r = rays(8)
    coarse = sampler.sample(r)
    w = torch.rand(len(coarse))
    fine = sampler.fine_samples(r, coarse, w)
    per_ray = torch.bincount(fine.ray_indices, minlength=len(r))
    assert (per_ray <= 48).all() and (per_ray > 40).all()
    assert (fine.t_ends >= fine.t_starts).all()
    for i in range(len(r)):
        ts = fine.t_starts[fine.ray_indices == i]
        assert (ts[1:] >= ts[:-1]).all()


def _sphere(x):
    return torch.where(x.norm(dim=-1) < 0.7, torch.full_like(x[:, 0], 50.0), torch.zeros_like(x[:, 0]))


def test_early_termination_drops_exactly_the_samples_behind_low_transmittance():
    from ppo_nerf.rendering import render_dense_reference
    from ppo_nerf.rendering import terminate_early
    from ppo_nerf.samplers.bins import pack_dense, uniform_bins

    r = rays(32)
    starts, ends = uniform_bins(r, 192, False)
    everything = torch.ones_like(starts, dtype=torch.bool)
    kept = pack_dense(starts, ends, terminate_early(r, starts, ends, everything, _sphere, 1e-2))
    # the dense reference's transmittance in front of each interval: T_i = prod_{j<i} (1 - alpha_j)
    sig = _sphere(r.midpoints(starts, ends).reshape(-1, 3)).view_as(starts)
    ref = render_dense_reference(starts, ends, sig, torch.zeros(*starts.shape, 3), torch.ones_like(starts, dtype=torch.bool),
                                 torch.ones(3))
    alpha = 1 - torch.exp(-sig * (ends - starts))
    trans = torch.cumprod(torch.cat([torch.ones_like(alpha[:, :1]), 1 - alpha[:, :-1]], 1), 1)
    assert torch.allclose(ref["weights"], trans * alpha, atol=1e-6)
    expected = (trans >= 1e-2).sum(1)
    assert torch.equal(torch.bincount(kept.ray_indices, minlength=len(r)), expected)
    assert expected.min() < 192  # some rays do stop


def test_early_termination_among_some_rays_leaves_the_others_whole():
    from ppo_nerf.rendering import terminate_early
    from ppo_nerf.samplers.bins import pack_dense, uniform_bins

    r = rays(32)
    starts, ends = uniform_bins(r, 192, False)
    keep = torch.ones_like(starts, dtype=torch.bool)
    among = torch.arange(len(r)) % 2 == 0
    everywhere = terminate_early(r, starts, ends, keep, _sphere, 1e-2).sum(1)
    some = terminate_early(r, starts, ends, keep, _sphere, 1e-2, among=among).sum(1)
    assert torch.equal(some[among], everywhere[among])
    assert (some[~among] == 192).all()
    assert terminate_early(r, starts, ends, keep, _sphere, 0.0) is keep
    assert terminate_early(r, starts, ends, keep, None, 1e-2) is keep


def test_early_termination_evaluates_nothing_behind_an_opaque_surface():
    """Front to back in slices: the densities behind a ray's termination are never asked for."""
    from ppo_nerf.rendering import terminate_early
    from ppo_nerf.samplers.bins import pack_dense, uniform_bins

    r = rays(32)
    starts, ends = uniform_bins(r, 192, False)
    keep = torch.ones_like(starts, dtype=torch.bool)
    asked = []

    def density(x):
        asked.append(len(x))
        return _sphere(x)

    kept = pack_dense(starts, ends, terminate_early(r, starts, ends, keep, density, 1e-2))
    assert sum(asked) < 0.75 * keep.sum()  # the sphere's far side and the space behind it
    assert sum(asked) >= len(kept)
