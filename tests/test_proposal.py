"""The proposal sampler (samplers/proposal.py) and mip-NeRF 360's losses (losses.py)."""

import json
import math

import pytest
import torch

from ppo_nerf.losses import distortion_loss, interlevel_loss, outer_bound, packed_distortion_loss
from ppo_nerf.rendering import transmittance_dense, weights_from_optical_depth
from ppo_nerf.samplers.bins import distances_from_unit, invert_cdf, stratified_unit_edges, unit_from_distances
from ppo_nerf.samplers.proposal import ProposalSampler, ProposalSamplerConfig
from ppo_nerf.space import SceneSpace


def _random_edges(r: int, k: int, g: torch.Generator) -> torch.Tensor:
    gaps = torch.rand(r, k, generator=g, dtype=torch.float64) + 0.05
    edges = torch.cat([torch.zeros(r, 1, dtype=torch.float64), torch.cumsum(gaps, 1)], 1)
    return edges / edges[:, -1:]  # (R, K+1), 0 to 1


def _outer_brute(edges, p_edges, p_w):
    r, k = edges.shape[0], edges.shape[1] - 1
    out = torch.zeros(r, k, dtype=p_w.dtype)
    for i in range(r):
        for a in range(k):
            for j in range(p_w.shape[1]):
                if p_edges[i, j] < edges[i, a + 1] and p_edges[i, j + 1] > edges[i, a]:
                    out[i, a] += p_w[i, j]
    return out


def test_outer_bound_is_the_overlapping_proposal_mass():
    g = torch.Generator().manual_seed(0)
    edges, p_edges = _random_edges(6, 9, g), _random_edges(6, 13, g)
    p_w = torch.rand(6, 13, generator=g, dtype=torch.float64)
    torch.testing.assert_close(outer_bound(edges, p_edges, p_w), _outer_brute(edges, p_edges, p_w))


def test_outer_bound_of_identical_intervals_is_the_weight_itself():
    g = torch.Generator().manual_seed(1)
    edges = _random_edges(3, 5, g)
    w = torch.rand(3, 5, generator=g, dtype=torch.float64)
    # a shared edge is no overlap: each interval overlaps only its own twin
    torch.testing.assert_close(outer_bound(edges, edges, w), w)


def test_interlevel_loss_against_brute_force_and_its_gradient_reaches_only_the_proposal():
    g = torch.Generator().manual_seed(2)
    edges, p_edges = _random_edges(4, 8, g), _random_edges(4, 16, g)
    w = torch.rand(4, 8, generator=g, dtype=torch.float64).requires_grad_()
    p_w = (0.3 * torch.rand(4, 16, generator=g, dtype=torch.float64)).requires_grad_()
    loss = interlevel_loss(edges, w, p_edges, p_w)
    bound = _outer_brute(edges, p_edges, p_w.detach())
    brute = ((w.detach() - bound).clamp_min(0) ** 2 / (w.detach() + 1e-7)).sum(1).mean()
    torch.testing.assert_close(loss.detach(), brute)
    loss.backward()
    assert w.grad is None and p_w.grad is not None and p_w.grad.abs().sum() > 0
    # a proposal that bounds the weights everywhere costs nothing
    assert float(interlevel_loss(edges, w, edges, w.detach() + 0.1)) == 0.0


def test_distortion_loss_against_brute_force():
    g = torch.Generator().manual_seed(3)
    edges = _random_edges(5, 12, g)
    w = torch.rand(5, 12, generator=g, dtype=torch.float64)
    mid = 0.5 * (edges[:, 1:] + edges[:, :-1])
    brute = []
    for i in range(5):
        pairs = sum(w[i, a] * w[i, b] * abs(mid[i, a] - mid[i, b]) for a in range(12) for b in range(12))
        brute.append(pairs + (w[i] ** 2 * (edges[i, 1:] - edges[i, :-1])).sum() / 3)
    torch.testing.assert_close(distortion_loss(edges, w), torch.stack(brute).mean())


@pytest.mark.parametrize("dtype", [torch.float64, torch.float32])
def test_packed_distortion_equals_the_dense_loss_with_the_left_out_intervals_at_zero(dtype):
    g = torch.Generator().manual_seed(5)
    r, k = 7, 16
    edges = _random_edges(r, k, g).to(dtype)
    w = torch.rand(r, k, generator=g, dtype=dtype)
    keep = torch.rand(r, k, generator=g) < 0.4
    keep[2] = False  # a ray with no sample at all
    keep[4] = False
    keep[4, 9] = True  # and one with a single sample
    ray, col = keep.nonzero(as_tuple=True)  # sorted by ray, then by distance: RaySamples' order
    w_packed = w[ray, col].clone().requires_grad_()
    got = packed_distortion_loss(ray, edges[ray, col], edges[ray, col + 1], w_packed, r)
    dense = torch.zeros(r, k, dtype=dtype).index_put((ray, col), w_packed)
    want = distortion_loss(edges, dense)
    torch.testing.assert_close(got, want)
    g_got, = torch.autograd.grad(got, w_packed, retain_graph=True)
    g_want, = torch.autograd.grad(want, w_packed)
    torch.testing.assert_close(g_got, g_want)
    empty = torch.zeros(0, dtype=dtype)
    assert float(packed_distortion_loss(ray[:0], empty, empty, empty, r)) == 0.0


def test_distortion_prefers_one_compact_peak_to_two():
    edges = torch.linspace(0, 1, 33)[None, :]
    one, two = torch.zeros(1, 32), torch.zeros(1, 32)
    one[0, 10] = 1.0
    two[0, 5], two[0, 25] = 0.5, 0.5
    assert distortion_loss(edges, one) < distortion_loss(edges, two)


@pytest.mark.parametrize("unbounded", [False, True])
def test_normalised_distance_round_trips(unbounded):
    g = torch.Generator().manual_seed(4)
    space = SceneSpace(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]), unbounded)
    origins = torch.randn(64, 3, generator=g) * 0.3 + torch.tensor([0.0, 0.0, 3.0])
    directions = torch.nn.functional.normalize(-origins + 0.3 * torch.randn(64, 3, generator=g), dim=-1)
    rays = space.ray_bundle(origins, directions)
    rays = rays[rays.far > rays.near]
    s = stratified_unit_edges(len(rays), 24, jitter=True, device=origins.device)
    t = distances_from_unit(rays, s)
    assert torch.all(t[:, 1:] >= t[:, :-1])
    torch.testing.assert_close(unit_from_distances(rays, t), s, atol=2e-5, rtol=0)


def test_invert_cdf_puts_samples_in_proportion_to_weight():
    edges = torch.linspace(0, 1, 5)[None, :]
    w = torch.tensor([[1.0, 0.0001, 3.0, 0.0001]])
    u = torch.linspace(0, 1, 4001)[None, :]
    x = invert_cdf(edges, w, u)
    assert torch.all(x[:, 1:] >= x[:, :-1])
    share = ((x >= 0.5) & (x < 0.75)).float().mean()
    assert abs(float(share) - 0.75) < 0.01


def _ball_density(x: torch.Tensor) -> torch.Tensor:
    """A soft ball of radius 0.5 at the origin: density 8 inside, nothing outside."""
    return 8.0 * (x.norm(dim=-1) < 0.5).float()


def _weights_of(density_fn, rays, s_edges):
    t = distances_from_unit(rays, s_edges)
    sd = density_fn(rays.midpoints(t[:, :-1], t[:, 1:]).reshape(-1, 3)).view(t.shape[0], -1) * (t[:, 1:] - t[:, :-1])
    return weights_from_optical_depth(sd)


def _ball_rays(space: SceneSpace, n: int, g: torch.Generator):
    origins = torch.nn.functional.normalize(torch.randn(n, 3, generator=g), dim=-1) * 3.0
    target = 0.3 * torch.randn(n, 3, generator=g)
    return space.ray_bundle(origins, torch.nn.functional.normalize(target - origins, dim=-1))


def test_proposal_sampler_learns_to_put_its_samples_where_the_weights_are():
    """Trained by the interlevel loss alone against a known field (a ball), the proposal's final
    samples gather in the stretch of each ray that holds 90 % of the field's weight; uniform samples
    do not (the measured concentration)."""
    torch.manual_seed(0)
    g = torch.Generator().manual_seed(5)
    space = SceneSpace(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]), unbounded=True)
    cfg = ProposalSamplerConfig(proposal_samples=(64, 32), n_samples=16, max_resolutions=(64, 128),
                                log2_hashmap_size=14)
    sampler = ProposalSampler(cfg, space).train()
    opt = torch.optim.Adam(sampler.parameters(), lr=1e-2, eps=1e-15)
    for _ in range(100):
        rays = _ball_rays(space, 128, g)
        samples, levels = sampler.sample_train(rays, None, progress=1.0)
        s = samples.extras["s_edges"]
        w = _weights_of(_ball_density, rays, s)
        loss = sum(interlevel_loss(s, w, ls, lw) for ls, lw in levels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    sampler.eval()
    rays = _ball_rays(space, 512, g)
    dense = stratified_unit_edges(len(rays), 2048, False, rays.origins.device)
    w = _weights_of(_ball_density, rays, dense)
    hit = w.sum(1) > 0.5
    cdf = torch.cumsum(w, 1) / w.sum(1, keepdim=True).clamp_min(1e-9)
    mid = 0.5 * (dense[:, 1:] + dense[:, :-1])
    lo = mid.gather(1, torch.searchsorted(cdf, torch.full((len(rays), 1), 0.05)).clamp(max=2047))
    hi = mid.gather(1, torch.searchsorted(cdf, torch.full((len(rays), 1), 0.95)).clamp(max=2047))

    def concentration(s_edges):
        m = 0.5 * (s_edges[:, 1:] + s_edges[:, :-1])
        return float(((m >= lo) & (m <= hi))[hit].float().mean())

    proposal = concentration(sampler.sample(rays).extras["s_edges"])
    uniform = concentration(stratified_unit_edges(len(rays), cfg.n_samples, False, rays.origins.device))
    assert uniform < 0.15, uniform
    assert proposal > 0.4 and proposal > 4 * uniform, (proposal, uniform)


def test_ngp_prop_run_trains_its_proposal_networks_and_reports_field_samples(tiny_proposal_run):
    from ppo_nerf.pipeline import load_run

    summary = json.loads((tiny_proposal_run / "train_summary.json").read_text())
    assert summary["final_val_samples_per_ray"] == 32.0 and math.isfinite(summary["final_val_psnr"])
    cfg, model, _, _ = load_run(tiny_proposal_run, torch.device("cpu"))
    assert cfg.model.unbounded is True and cfg.model.sampler.kind == "proposal"
    fresh = ProposalSampler(cfg.model.sampler.proposal, model.space)
    for trained, init in zip(model.sampler.networks, fresh.networks):
        assert not torch.equal(trained.mlp[0].weight, init.mlp[0].weight)  # trained by the interlevel loss
    names = [g["name"] for g in model.param_groups(1e-2, 1e-15, 0.0)]
    assert names == ["grid", "mlp", "proposal"]


def test_ngp_prop_exports_an_occupancy_grid_distilled_from_its_field(tiny_proposal_run, tmp_path):
    from ppo_nerf.web.bundle import load_bundle
    from ppo_nerf.web.export import export_run

    export_run(tiny_proposal_run, tmp_path / "bundle")
    manifest, model = load_bundle(tmp_path / "bundle")
    sampler = manifest["sampler"]
    assert sampler["kind"] == "occupancy" and sampler["modes"] == ["occupancy", "uniform"]
    assert "distilled" in sampler["occupancy"] and 0.0 < sampler["occupancy"]["occupied_fraction"] <= 1.0


def test_samplers_compares_the_proposal_with_the_distilled_grid(tiny_proposal_run, tmp_path):
    from ppo_nerf.eval.fronts import SweepConfig, compare_samplers

    sweep = SweepConfig(early_terminations=(0.0,), rule_taus=(0.1,), rule_epsilons=(1e-2,), proposal_samples=(8, 32))
    report = compare_samplers(tiny_proposal_run, tmp_path / "out", max_views=1, device="cpu", sweep=sweep,
                              plot=False, print_fn=lambda *a: None)
    points = [p for p in report["points"] if p["sampler"] == "proposal"]
    assert [p["samples_per_ray"] for p in points] == [8.0, 32.0]
    assert {"uniform", "occupancy", "rule", "proposal"} <= set(report["fronts"])


def test_proposal_sampler_gathers_at_the_environment_scenes_surfaces(tmp_path):
    """On the generated environment scene (make-scene --environment) whose true depth is known, the
    field's weights are taken as an opaque surface at that depth; trained by the interlevel loss
    against them, the proposal puts its samples near the surfaces, uniform samples do not."""
    from ppo_nerf.data.dataset import load_dataset
    from ppo_nerf.data.scene_generator import make_environment_scene
    from ppo_nerf.engine.pixels import PixelSampler

    torch.manual_seed(0)
    scene = make_environment_scene(tmp_path / "room", n_views=6, resolution=24, seed=0)
    data = load_dataset(scene, "all", depth=True)
    space = SceneSpace(data.inner_aabb, unbounded=True)
    pixels = PixelSampler(data, torch.device("cpu"))
    cfg = ProposalSamplerConfig(proposal_samples=(64, 32), n_samples=16, max_resolutions=(64, 128), log2_hashmap_size=14)
    sampler = ProposalSampler(cfg, space).train()
    opt = torch.optim.Adam(sampler.parameters(), lr=1e-2, eps=1e-15)

    def surface_weights(rays, s_edges, depth):  # all of a ray's weight in the interval holding its depth
        t = distances_from_unit(rays, s_edges)
        return ((t[:, :-1] <= depth[:, None]) & (t[:, 1:] > depth[:, None])).float()

    for _ in range(100):
        rays, _, depth = pixels.depth_rays(128, space)
        samples, levels = sampler.sample_train(rays, None, progress=1.0)
        s = samples.extras["s_edges"]
        loss = sum(interlevel_loss(s, surface_weights(rays, s, depth), ls, lw) for ls, lw in levels)
        opt.zero_grad()
        loss.backward()
        opt.step()
    sampler.eval()
    rays, _, depth = pixels.depth_rays(512, space)
    s_depth = unit_from_distances(rays, depth[:, None])  # (R, 1) where each surface is, in s

    def concentration(s_edges):  # the share of samples within 0.05 of the surface in s
        m = 0.5 * (s_edges[:, 1:] + s_edges[:, :-1])
        return float(((m - s_depth).abs() < 0.05).float().mean())

    proposal = concentration(sampler.sample(rays).extras["s_edges"])
    uniform = concentration(stratified_unit_edges(len(rays), cfg.n_samples, False, rays.origins.device))
    assert uniform < 0.15, uniform
    assert proposal > 0.4 and proposal > 3 * uniform, (proposal, uniform)


def test_weights_from_optical_depth_are_the_dense_composites_weights():
    sd = torch.rand(5, 9, generator=torch.Generator().manual_seed(6), dtype=torch.float64) * 2
    alphas = 1.0 - torch.exp(-sd)
    torch.testing.assert_close(weights_from_optical_depth(sd), transmittance_dense(alphas) * alphas)


@pytest.mark.parametrize("unbounded", [False, True])
def test_the_training_step_adds_the_distortion_loss_of_its_samples_in_normalised_distance(unbounded):
    from ppo_nerf.engine.distributed import FieldStep
    from ppo_nerf.rays import RaySamples

    g = torch.Generator().manual_seed(6)
    space = SceneSpace(torch.tensor([[-1.0] * 3, [1.0] * 3]), unbounded)
    origins = torch.tensor([[0.0, 0.0, -3.0]]).repeat(3, 1) + 0.1 * torch.randn(3, 3, generator=g)
    rays = space.ray_bundle(origins, torch.nn.functional.normalize(torch.randn(3, 3, generator=g) * 0.1 + torch.tensor([0, 0, 1.0]), dim=-1))
    s = torch.sort(torch.rand(3, 9, generator=g), 1).values  # (R, 9) normalised edges: 8 intervals a ray
    t = distances_from_unit(rays, s)
    keep = torch.rand(3, 8, generator=g) < 0.6
    ray, col = keep.nonzero(as_tuple=True)
    samples = RaySamples(ray, t[ray, col], t[ray, col + 1], 3)
    weights = torch.rand(len(ray), generator=g)
    dense = torch.zeros(3, 8).index_put((ray, col), weights)

    class Fixed(torch.nn.Module):  # a model whose forward is these samples and weights
        def training_forward(self, rays, background, progress):
            return {"ray_samples": samples, "weights": weights, "rgb": torch.zeros(3, 3)}

        def training_loss(self, out, target):
            return torch.zeros(())

    param = torch.nn.Parameter(torch.zeros(1))
    loss, _ = FieldStep(Fixed(), [param], distortion=0.5)(rays, None, torch.zeros(3, 3), 0.0)
    torch.testing.assert_close(loss, 0.5 * distortion_loss(unit_from_distances(rays, t).clamp(0, 1), dense),
                               rtol=1e-4, atol=1e-6)
    off, _ = FieldStep(Fixed(), [param])(rays, None, torch.zeros(3, 3), 0.0)
    assert float(off) == 0.0
