"""The fused MLP (fields/fused_mlp.py) equals the plain nn.Sequential, forward and backward, in
fp32 (float rounding) and in bf16 (bf16 rounding, against both the fp32 net and its autocast)."""

import pytest
import torch

from ppo_nerf.fields.fused_mlp import fused_mlp, linear_layers, reference_mlp
from ppo_nerf.mlp import mlp


def _run(fn, net, x, dtype):
    """Output, and the gradients of x and of every parameter, for a fixed random upstream gradient."""
    for p in net.parameters():
        p.grad = None
    x = x.detach().clone().requires_grad_()
    y = fn(net, x, dtype)
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(1))
    (y.float() * g).sum().backward()
    return [y.float(), x.grad] + [p.grad.clone() for p in net.parameters()]


def _rel(a, b):
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@pytest.mark.parametrize("shape", [(32, 64, 1, 16), (31, 64, 2, 3), (5, 8, 3, 2)])
def test_fused_equals_reference_fp32(shape):
    torch.manual_seed(0)
    net = mlp(*shape)
    x = torch.randn(300, shape[0])
    ref = _run(reference_mlp, net, x, torch.float32)
    fused = _run(fused_mlp, net, x, torch.float32)
    for a, b in zip(fused, ref):
        assert a.dtype == b.dtype == torch.float32
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


@pytest.mark.parametrize("shape", [(32, 64, 1, 16), (31, 64, 2, 3)])
def test_fused_bf16_within_bf16_rounding_of_fp32_and_autocast(shape):
    torch.manual_seed(0)
    net = mlp(*shape)
    x = torch.randn(2000, shape[0])
    exact = _run(reference_mlp, net, x, torch.float32)
    autocast = _run(reference_mlp, net, x, torch.bfloat16)
    fused = _run(fused_mlp, net, x, torch.bfloat16)
    assert fused[0].dtype == torch.float32 and all(g.dtype == torch.float32 for g in fused[1:])  # fp32 masters
    for a, b, c in zip(fused, exact, autocast):
        # the same bf16 maths as autocast (up to accumulation order), and bf16's own distance from
        # fp32: 8 significant bits, rounded again at every layer and in the upstream gradient
        assert _rel(a, c) < 1e-2, _rel(a, c)
        assert _rel(a, b) < 1e-1, _rel(a, b)
    # and bf16 really was used: not bit-equal to fp32
    assert _rel(fused[0], exact[0]) > 1e-5


def test_fused_without_onednn_takes_the_addmm_path(monkeypatch):
    torch.manual_seed(0)
    net = mlp(16, 32, 2, 4)
    x = torch.randn(100, 16)
    fast = _run(fused_mlp, net, x, torch.float32)
    monkeypatch.setattr(torch.backends.mkldnn, "is_available", lambda: False)
    plain = _run(fused_mlp, net, x, torch.float32)
    for a, b in zip(plain, fast):
        torch.testing.assert_close(a, b, rtol=1e-5, atol=1e-6)


def test_relu_mask_at_zero_matches_nn_relu():
    # inputs that make many pre-activations exactly 0: the mask must be nn.ReLU's (gradient 0 at 0)
    net = mlp(4, 8, 1, 2)
    with torch.no_grad():
        net[0].weight.zero_()
        net[0].bias.copy_(torch.tensor([0.0, 1.0] * 4))
    x = torch.randn(50, 4)
    for a, b in zip(_run(fused_mlp, net, x, torch.float32), _run(reference_mlp, net, x, torch.float32)):
        torch.testing.assert_close(a, b)


def test_linear_layers_rejects_other_nets():
    with pytest.raises(ValueError):
        linear_layers(torch.nn.Sequential(torch.nn.Linear(2, 2), torch.nn.Tanh(), torch.nn.Linear(2, 1)))
