import math

import pytest
import torch

from ppo_nerf.rays import RaySamples, intersect_aabb
from ppo_nerf.rendering import exclusive_segment_cumsum, render_dense_reference, volume_render


def dense_to_packed(t_starts, t_ends, mask):
    r, k = mask.shape
    ray, b = mask.nonzero(as_tuple=True)
    return RaySamples(ray, t_starts[ray, b], t_ends[ray, b], r, extras={"bin_index": b}), (ray, b)


def test_constant_density_slab_has_known_transmittance():
    # One ray through a slab of density 2 and thickness 0.5, cut into 50 intervals: T = exp(-1).
    k = 50
    edges = torch.linspace(1.0, 1.5, k + 1)
    samples = RaySamples(torch.zeros(k, dtype=torch.long), edges[:-1], edges[1:], 1)
    sigma = torch.full((k,), 2.0)
    rgb = torch.tensor([1.0, 0.0, 0.0]).expand(k, 3)
    out = volume_render(samples, sigma, rgb, torch.tensor([0.0, 0.0, 1.0]))
    assert out["opacity"].item() == pytest.approx(1 - math.exp(-1.0), abs=1e-6)
    assert out["rgb"][0].tolist() == pytest.approx([1 - math.exp(-1.0), 0.0, math.exp(-1.0)], abs=1e-6)
    # Expected depth of an exponential distribution truncated to the slab.
    lam, a, b = 2.0, 1.0, 1.5
    z = 1 - math.exp(-lam * (b - a))
    expected = a + (1 / lam) - (b - a) * math.exp(-lam * (b - a)) / z
    assert out["depth"].item() == pytest.approx(expected, abs=2e-3)


def test_empty_ray_gives_background():
    samples = RaySamples(torch.zeros(0, dtype=torch.long), torch.zeros(0), torch.zeros(0), 3)
    bg = torch.tensor([0.2, 0.4, 0.6])
    out = volume_render(samples, torch.zeros(0), torch.zeros(0, 3), bg)
    assert torch.allclose(out["rgb"], bg.expand(3, 3))
    assert out["samples_per_ray"].tolist() == [0, 0, 0]


def test_zero_density_gives_background():
    k = 10
    edges = torch.linspace(0, 1, k + 1)
    samples = RaySamples(torch.zeros(k, dtype=torch.long), edges[:-1], edges[1:], 1)
    out = volume_render(samples, torch.zeros(k), torch.rand(k, 3), torch.ones(3))
    assert torch.allclose(out["rgb"], torch.ones(1, 3))


def test_packed_equals_dense_reference_forward_and_backward():
    torch.manual_seed(0)
    r, k = 7, 33
    edges = torch.sort(torch.rand(r, k + 1) * 4, dim=1).values
    t0, t1 = edges[:, :-1], edges[:, 1:]
    mask = torch.rand(r, k) > 0.4
    mask[2] = False  # one ray with no samples at all
    sigma = (torch.rand(r, k) * 3).requires_grad_()
    rgb = torch.rand(r, k, 3).requires_grad_()
    bg = torch.tensor([0.1, 0.5, 0.9])
    ref = render_dense_reference(t0, t1, sigma, rgb, mask, bg)
    samples, (ray, b) = dense_to_packed(t0, t1, mask)
    out = volume_render(samples, sigma[ray, b], rgb[ray, b], bg)
    assert torch.allclose(out["rgb"], ref["rgb"], atol=1e-6)
    assert torch.allclose(out["opacity"], ref["opacity"], atol=1e-6)
    assert torch.allclose(out["weights"], ref["weights"][ray, b], atol=1e-6)
    g = torch.randn(r, 3)
    ga = torch.autograd.grad((out["rgb"] * g).sum(), [sigma, rgb])
    gb = torch.autograd.grad((ref["rgb"] * g).sum(), [sigma, rgb])
    for a, b_ in zip(ga, gb):
        assert torch.allclose(a, b_, atol=1e-5)


def test_exclusive_segment_cumsum():
    v = torch.tensor([1.0, 2.0, 3.0, 4.0, 5.0])
    idx = torch.tensor([0, 0, 2, 2, 2])
    assert exclusive_segment_cumsum(v, idx, 3).tolist() == [0.0, 1.0, 0.0, 3.0, 7.0]


def test_aabb_intersection():
    aabb = torch.tensor([[-1.0, -1, -1], [1, 1, 1]])
    o = torch.tensor([[0.0, 0, 3], [0.0, 5, 3], [0.0, 0, 0]])
    d = torch.tensor([[0.0, 0, -1], [0.0, 0, -1], [1.0, 0, 0]])
    near, far = intersect_aabb(o, d, aabb)
    assert near.tolist() == pytest.approx([2.0, far[1].item(), 0.0])
    assert far[0].item() == pytest.approx(4.0)
    assert far[1] <= near[1]  # a miss is an empty segment
    assert far[2].item() == pytest.approx(1.0)
