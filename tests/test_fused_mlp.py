"""The fused MLP (fields/fused_mlp.py: the oneDNN node and the tiled C++ kernel) equals the plain
nn.Sequential, forward and backward, in fp32 (float rounding) and in bf16 (bf16 rounding, against
both the fp32 net and its autocast)."""

import functools

import pytest
import torch

from ppo_nerf import native
from ppo_nerf.fields import fused_mlp as fused_mlp_module
from ppo_nerf.fields.fused_mlp import fused_mlp, linear_layers, reference_mlp
from ppo_nerf.mlp import mlp

needs_cpp = pytest.mark.skipif(fused_mlp_module.EXTENSION.load() is None,
                               reason=f"C++ MLP kernel unavailable: {fused_mlp_module.EXTENSION.error}")


def _run(fn, net, x, dtype):
    """Output, and the gradients of x and of every parameter, for a fixed random upstream gradient."""
    for p in net.parameters():
        p.grad = None
    x = x.detach().clone().requires_grad_()
    y = fn(net, x, dtype)
    g = torch.randn(y.shape, generator=torch.Generator().manual_seed(1))
    (y.float() * g).sum().backward()
    return [y.float(), x.grad] + [p.grad.clone() for p in net.parameters()]


def _close(a, b):
    """fp32 equality up to summation order: the weight gradients sum over every point, and each
    kernel sums in its own order (the C++ one by tiles of 96, then over threads)."""
    torch.testing.assert_close(a, b, rtol=1e-4, atol=1e-5 * max(1.0, float(b.detach().abs().max()) if b.numel() else 0.0))


def _rel(a, b):
    a, b = a.detach(), b.detach()
    return float((a - b).norm() / b.norm().clamp_min(1e-12))


@pytest.mark.parametrize("kernel", ["onednn", pytest.param("cpp", marks=needs_cpp)])
@pytest.mark.parametrize("shape", [(32, 64, 1, 16), (31, 64, 2, 3), (5, 8, 3, 2), (90, 64, 2, 192)])
def test_fused_equals_reference_fp32(shape, kernel):
    torch.manual_seed(0)
    net = mlp(*shape)
    x = torch.randn(300, shape[0])
    ref = _run(reference_mlp, net, x, torch.float32)
    fused = _run(functools.partial(fused_mlp, kernel=kernel), net, x, torch.float32)
    for a, b in zip(fused, ref):
        assert a.dtype == b.dtype == torch.float32
        _close(a, b)


@needs_cpp
@pytest.mark.parametrize("n", [0, 1, 5, 95, 96, 97, 200])
def test_cpp_kernel_on_partial_tiles(n):
    """The kernel takes 96 rows a tile and 6 rows a micro-kernel: every remainder, and none."""
    torch.manual_seed(n)
    net = mlp(31, 64, 2, 3)
    x = torch.randn(n, 31)
    for a, b in zip(_run(fused_mlp, net, x, torch.float32), _run(reference_mlp, net, x, torch.float32)):
        _close(a, b)


@needs_cpp
def test_cpp_kernel_without_input_gradient_and_without_grad_mode():
    torch.manual_seed(0)
    net = mlp(32, 64, 1, 16)
    x = torch.randn(500, 32)  # no requires_grad: the backward skips the input gradient
    fused_mlp(net, x).square().sum().backward()
    got = [p.grad.clone() for p in net.parameters()]
    net.zero_grad()
    net(x).square().sum().backward()
    for a, b in zip(got, [p.grad for p in net.parameters()]):
        _close(a, b)
    with torch.no_grad():  # rendering: the forward saves nothing and has no graph
        y = fused_mlp(net, x)
    assert not y.requires_grad
    _close(y, net(x).detach())


@needs_cpp
def test_cpp_kernel_is_deterministic():
    torch.manual_seed(0)
    net = mlp(32, 64, 2, 3)
    x = torch.randn(5000, 32)
    first, second = _run(fused_mlp, net, x, torch.float32), _run(fused_mlp, net, x, torch.float32)
    assert all(torch.equal(a, b) for a, b in zip(first, second))


def test_without_the_cpp_kernel_the_onednn_node_runs(monkeypatch):
    """No compiler (or PPO_NERF_NO_CPP): the same values from the oneDNN node, and no error."""
    torch.manual_seed(0)
    net = mlp(31, 64, 2, 3)
    x = torch.randn(100, 31)
    monkeypatch.setenv("PPO_NERF_NO_CPP", "1")
    monkeypatch.setattr(fused_mlp_module, "EXTENSION", native.Extension("mlp", fused_mlp_module.EXTENSION.source))
    assert not fused_mlp_module.cpp_runs(linear_layers(net), x.device, torch.float32)
    for a, b in zip(_run(fused_mlp, net, x, torch.float32), _run(reference_mlp, net, x, torch.float32)):
        _close(a, b)


def test_cpp_kernel_is_not_used_where_it_cannot_run():
    net = mlp(32, 60, 1, 16)  # a hidden width that is not a multiple of 8
    cpu = torch.device("cpu")
    assert not fused_mlp_module.cpp_runs(linear_layers(net), cpu, torch.float32)
    assert not fused_mlp_module.cpp_runs(linear_layers(mlp(32, 64, 1, 16)), cpu, torch.bfloat16)
    assert not fused_mlp_module.cpp_runs(linear_layers(mlp(32, 64, 1, 16)), torch.device("cuda"), torch.float32)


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
        _close(a, b)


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


def test_the_field_gives_the_same_values_and_gradients_on_every_mlp_backend():
    from ppo_nerf.encodings.hash_grid import HashGridConfig
    from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig
    from ppo_nerf.space import SceneSpace

    torch.manual_seed(0)
    grid = HashGridConfig(log2_hashmap_size=12, max_resolution=64, init_scale=0.5)
    space = SceneSpace(torch.tensor([[-1.0, -1, -1], [1, 1, 1]]))
    x, d = torch.rand(700, 3) * 2 - 1, torch.nn.functional.normalize(torch.randn(700, 3), dim=-1)
    results = {}
    for backend in ("torch", "fused", "cpp", "auto"):
        field = NGPField(NGPFieldConfig(grid=grid, precision="fp32", mlp_backend=backend), space)
        if results:
            field.load_state_dict(first.state_dict())
        else:
            first = field
        density, rgb = field(x, d)
        (density.sum() + rgb.square().sum()).backward()
        results[backend] = [density, rgb] + [p.grad for p in field.parameters()]
    for backend in ("fused", "cpp", "auto"):
        for a, b in zip(results[backend], results["torch"]):
            _close(a.detach(), b.detach())
    expected = "cpp" if fused_mlp_module.EXTENSION.load() is not None else "fused"
    assert NGPField(NGPFieldConfig(grid=grid, precision="fp32"), space).mlp_kernel(torch.device("cpu")) == expected
    assert NGPField(NGPFieldConfig(grid=grid, mlp_backend="fused"), space).mlp_kernel(torch.device("cpu")) == "fused"
    assert NGPField(NGPFieldConfig(grid=grid, precision="fp32"), space).mlp_kernel(torch.device("cuda")) == "torch"


def test_mlp_backend_flag_sets_the_field_and_a_resume_may_change_it(tmp_path):
    from ppo_nerf.cli import make_parser
    from ppo_nerf.commands import build_train_config, resume_config
    from ppo_nerf.configs import preset
    from ppo_nerf.pipeline import save_config

    base = ["train", "--data", "x", "--preset", "ngp-occ", "--output", "y"]
    assert build_train_config(make_parser().parse_args(base)).model.ngp.mlp_backend == "auto"
    assert build_train_config(make_parser().parse_args(base + ["--mlp-backend", "fused"])).model.ngp.mlp_backend == "fused"
    with pytest.raises(SystemExit):
        make_parser().parse_args(base + ["--mlp-backend", "gpu"])
    cfg = preset("ngp-occ")
    cfg.data = str(tmp_path)
    save_config(tmp_path / "run", cfg)
    args = make_parser().parse_args(["train", "--resume", str(tmp_path / "run"), "--mlp-backend", "torch"])
    assert resume_config(args).model.ngp.mlp_backend == "torch"


def test_a_run_records_its_mlp_kernel(tiny_scene, tmp_path, small_config):
    import json

    from ppo_nerf.engine.trainer import train

    run = tmp_path / "run"
    summary = train(small_config("ngp-occ", tiny_scene, 2), run, quiet=True)
    expected = "cpp" if fused_mlp_module.EXTENSION.load() is not None else "fused"
    assert summary["mlp_kernel"] == expected
    lines = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert [line["mlp_kernel"] for line in lines if "mlp_kernel" in line] == [expected]


@needs_cpp
def test_cpp_kernel_passes_a_nan_on_as_nn_relu_does():
    """The training step's NaN guard looks at the loss: a NaN input must reach the output (nn.ReLU
    keeps NaN), not be clamped to 0 by the ReLU, and its gradient must stay NaN as autograd's."""
    torch.manual_seed(0)
    net = mlp(32, 64, 2, 3)
    x = torch.randn(20, 32)
    x[3, 5] = float("nan")
    got, ref = _run(fused_mlp, net, x, torch.float32), _run(reference_mlp, net, x, torch.float32)
    assert torch.isnan(got[0][3]).all() and torch.isfinite(got[0][[0, 1, 2, 4]]).all()
    for a, b in zip(got, ref):
        assert torch.equal(torch.isnan(a), torch.isnan(b))
