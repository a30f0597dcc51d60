"""Encodings: hash grid fast paths vs the float64 eager reference; SH; frequency encoding."""

from __future__ import annotations

import logging
import math

import pytest
import torch

from ppo_nerf import native
from ppo_nerf.encodings import hash_grid_fast
from ppo_nerf.encodings.frequency import FrequencyEncoding, frequency_encode
from ppo_nerf.encodings.hash_grid import HashGridConfig, HashGridEncoding
from ppo_nerf.encodings.hash_grid_reference import compute_layout, reference_encode
from ppo_nerf.encodings.spherical_harmonics import SHEncoding, sh_encode

# L=4, T=2^10: levels 4, 8 are dense (5^3, 9^3 <= 1024), 16, 32 are hashed
MIXED = HashGridConfig(n_levels=4, n_features_per_level=2, log2_hashmap_size=10, base_resolution=4, max_resolution=32)
ALL_DENSE = HashGridConfig(n_levels=2, n_features_per_level=2, log2_hashmap_size=12, base_resolution=4, max_resolution=8)
ALL_HASHED_F4 = HashGridConfig(n_levels=3, n_features_per_level=4, log2_hashmap_size=8, base_resolution=8, max_resolution=20)
ODD_F3 = HashGridConfig(n_levels=3, n_features_per_level=3, log2_hashmap_size=9, base_resolution=3, max_resolution=17)
CONFIGS = [MIXED, ALL_DENSE, ALL_HASHED_F4, ODD_F3]


def _cpp_available() -> bool:
    return hash_grid_fast.load_extension() is not None


BACKENDS = [
    "torch",
    pytest.param(
        "cpp",
        marks=pytest.mark.skipif(
            not _cpp_available(), reason=f"C++ extension unavailable: {hash_grid_fast.extension_error()}"
        ),
    ),
]


def _points(cfg: HashGridConfig, n: int = 500, seed: int = 0) -> torch.Tensor:
    """Random points plus exact grid vertices of every level, the corners 0 and 1, and faces at 1.0."""
    gen = torch.Generator().manual_seed(seed)
    pts = [torch.rand(n, 3, generator=gen, dtype=torch.float64)]
    for res in compute_layout(cfg).resolutions:
        pts.append(torch.randint(0, res + 1, (20, 3), generator=gen).double() / res)
    edge = torch.rand(30, 3, generator=gen, dtype=torch.float64)
    edge[:10, 0] = 1.0
    edge[10:20, 1] = 1.0
    edge[20:, 2] = 0.0
    pts += [edge, torch.tensor([[1.0, 1.0, 1.0], [0.0, 0.0, 0.0], [1.0, 0.0, 1.0]], dtype=torch.float64)]
    return torch.cat(pts)


def _table(cfg: HashGridConfig, seed: int = 1) -> torch.Tensor:
    lay = compute_layout(cfg)
    gen = torch.Generator().manual_seed(seed)
    return torch.randn(lay.n_rows, lay.n_features, generator=gen, dtype=torch.float64)


def test_layout_sizes_and_dense_prefix():
    lay = compute_layout(MIXED)
    assert lay.resolutions == (4, 8, 16, 32)
    assert lay.dense == (True, True, False, False)
    assert all(s % 8 == 0 for s in lay.sizes)
    assert lay.sizes[0] == 128 and lay.sizes[1] == 736 and lay.sizes[2] == 1024  # 5^3=125 -> 128, 9^3=729 -> 736
    assert lay.offsets == (0, 128, 864, 1888) and lay.n_rows == 2912
    full = compute_layout(HashGridConfig())
    assert full.resolutions[0] == 16 and full.resolutions[-1] == 2048
    assert max(full.sizes) == 1 << 19 and full.n_dense == 5


@pytest.mark.parametrize("backend", BACKENDS)
@pytest.mark.parametrize("cfg", CONFIGS, ids=["mixed", "all-dense", "hashed-F4", "F3"])
def test_fast_matches_reference_float64(backend, cfg):
    lay = compute_layout(cfg)
    lt = hash_grid_fast.LayoutTensors(lay, torch.device("cpu"))
    x = _points(cfg)
    table = _table(cfg)
    grad_out = torch.randn(x.shape[0], lay.n_levels * lay.n_features, dtype=torch.float64)

    t_ref = table.clone().requires_grad_()
    x_ref = x.clone().requires_grad_()
    ref = reference_encode(x_ref, t_ref, cfg)
    ref.backward(grad_out)

    t_fast = table.clone().requires_grad_()
    x_fast = x.clone().requires_grad_()
    out = hash_grid_fast.fast_encode(x_fast, t_fast, lt, backend)
    out.backward(grad_out)

    assert out.shape == ref.shape == (x.shape[0], lay.n_levels * lay.n_features)
    torch.testing.assert_close(out, ref, rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(t_fast.grad, t_ref.grad, rtol=1e-10, atol=1e-10)
    # dL/dx: compare away from exact vertices (the derivative jumps there)
    interior = slice(0, 500)
    torch.testing.assert_close(x_fast.grad[interior], x_ref.grad[interior], rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("backend", BACKENDS)
def test_module_float32_matches_reference(backend):
    torch.manual_seed(0)
    enc = HashGridEncoding(HashGridConfig(**{**MIXED.__dict__, "backend": backend}))
    assert enc.out_dim == 8 and enc.params.dtype == torch.float32
    assert enc.params.shape == (2912, 2) and enc.params.abs().max() <= 1e-4
    assert enc.backend_for(torch.device("cpu")) == backend
    with torch.no_grad():
        enc.params.copy_(_table(MIXED).float())
    x = _points(MIXED).float()
    out = enc(x)
    assert out.dtype == torch.float32
    out.square().sum().backward()
    t_ref = enc.params.detach().double().requires_grad_()
    ref = reference_encode(x.double(), t_ref, MIXED)
    ref.square().sum().backward()
    torch.testing.assert_close(out.double(), ref, rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(enc.params.grad.double(), t_ref.grad, rtol=1e-4, atol=1e-4)


@pytest.mark.skipif(not _cpp_available(), reason=f"C++ extension unavailable: {hash_grid_fast.extension_error()}")
def test_cpp_matches_torch_float32():
    lay = compute_layout(MIXED)
    lt = hash_grid_fast.LayoutTensors(lay, torch.device("cpu"))
    x = torch.rand(4000, 3)
    outs, grads = [], []
    for backend in ("torch", "cpp"):
        t = _table(MIXED).float().requires_grad_()
        out = hash_grid_fast.fast_encode(x, t, lt, backend)
        out.backward(torch.ones_like(out))
        outs.append(out)
        grads.append(t.grad)
    torch.testing.assert_close(outs[0], outs[1], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grads[0], grads[1], rtol=1e-5, atol=1e-5)


F1 = HashGridConfig(n_levels=5, n_features_per_level=1, log2_hashmap_size=10, base_resolution=3, max_resolution=40)
F8 = HashGridConfig(n_levels=3, n_features_per_level=8, log2_hashmap_size=9, base_resolution=5, max_resolution=30)


@pytest.mark.skipif(not _cpp_available(), reason=f"C++ extension unavailable: {hash_grid_fast.extension_error()}")
@pytest.mark.parametrize("cfg", [MIXED, ALL_DENSE, ALL_HASHED_F4, F1, F8], ids=["F2", "dense", "F4", "F1", "F8"])
@pytest.mark.parametrize("n", [0, 1, 7, 8, 9, 61])
def test_cpp_float32_lanes_match_torch(cfg, n):
    """The C++ float32 path (8 points a vector lane, rows in 32 bits) against the torch backend, on
    every partial block (n % 8), on exact vertices, the faces at 0 and 1, outside [0, 1] and NaN."""
    lay = compute_layout(cfg)
    lt = hash_grid_fast.LayoutTensors(lay, torch.device("cpu"))
    pts = _points(cfg).float()
    pts = torch.cat([pts, torch.tensor([[float("nan"), 0.3, 0.7], [1.5, -0.2, 0.5]])])
    gen = torch.Generator().manual_seed(n)
    x = pts[torch.randperm(len(pts), generator=gen)[:n]]
    grad_out = torch.randn(n, lay.n_levels * lay.n_features, generator=gen)
    outs, grads = [], []
    for backend in ("torch", "cpp"):
        t = _table(cfg).float().requires_grad_()
        out = hash_grid_fast.fast_encode(torch.nan_to_num(x, nan=0.0) if backend == "torch" else x, t, lt, backend)
        out.backward(grad_out)
        outs.append(out)
        grads.append(t.grad)
    torch.testing.assert_close(outs[1], outs[0], rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grads[1], grads[0], rtol=1e-5, atol=1e-5)


def test_reference_backend_and_clamping():
    enc = HashGridEncoding(HashGridConfig(**{**MIXED.__dict__, "backend": "reference"}))
    x = torch.tensor([[1.5, -0.2, 0.5], [1.0, 0.0, 0.5]])
    out = enc(x)
    torch.testing.assert_close(out[0], out[1])  # outside [0, 1] is clamped


def test_extension_failure_falls_back(monkeypatch, caplog):
    fresh = native.Extension("hash_grid", hash_grid_fast.EXTENSION.source)
    monkeypatch.setattr(hash_grid_fast, "EXTENSION", fresh)
    monkeypatch.setenv("CXX", "definitely-not-a-compiler-xyz")
    with caplog.at_level(logging.WARNING):
        enc = HashGridEncoding(HashGridConfig(**{**MIXED.__dict__, "backend": "cpp"}))
        assert not fresh.tried  # nothing is built before a CPU forward wants it
        assert enc(torch.rand(10, 3)).shape == (10, 8)
    assert hash_grid_fast.load_extension() is None
    assert "compiler" in (hash_grid_fast.extension_error() or "")
    assert any("torch" in r.getMessage() for r in caplog.records)
    assert enc.backend_for(torch.device("cpu")) == "torch"


def test_extension_is_built_by_the_first_cpu_forward_only(monkeypatch):
    """A CUDA run never waits for the C++ build: building the encoding builds nothing, another
    device never asks for it, and the first CPU forward of a backend that can use it does."""
    calls = []
    monkeypatch.setattr(hash_grid_fast, "load_extension", lambda verbose=False: calls.append(1))  # returns None
    enc = HashGridEncoding(HashGridConfig(**MIXED.__dict__))
    assert calls == []
    assert enc.backend_for(torch.device("cuda")) == "torch" and calls == []
    assert HashGridEncoding(HashGridConfig(**{**MIXED.__dict__, "backend": "torch"}))(torch.rand(4, 3)).shape == (4, 8)
    assert calls == []
    assert enc(torch.rand(4, 3)).shape == (4, 8)
    assert calls == [1]


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
def test_cuda_torch_path_matches_cpu():
    enc = HashGridEncoding(HashGridConfig(**MIXED.__dict__))
    x = torch.rand(1000, 3)
    cpu = enc(x)
    enc_cuda = enc.cuda()
    assert enc_cuda.backend_for(torch.device("cuda")) == "torch"
    torch.testing.assert_close(enc_cuda(x.cuda()).cpu(), cpu, rtol=1e-5, atol=1e-6)


def test_sh_known_values():
    z = sh_encode(torch.tensor([[0.0, 0.0, 1.0]], dtype=torch.float64))[0]
    assert z.shape == (16,)
    assert z[0].item() == pytest.approx(0.28209479, abs=1e-8)  # Y_0^0 = 1 / (2 sqrt(pi))
    assert z[2].item() == pytest.approx(0.48860251, abs=1e-8)  # sqrt(3 / (4 pi)) z
    assert z[6].item() == pytest.approx(0.63078313, abs=1e-7)  # sqrt(5 / (16 pi)) (3z^2 - 1)
    assert z[12].item() == pytest.approx(0.74635267, abs=1e-7)  # sqrt(7 / (16 pi)) (5z^3 - 3z)
    for i in (1, 3, 4, 5, 7, 8, 9, 10, 11, 13, 14, 15):
        assert z[i].item() == pytest.approx(0.0, abs=1e-12)
    x = sh_encode(torch.tensor([[1.0, 0.0, 0.0]], dtype=torch.float64))[0]
    assert x[3].item() == pytest.approx(-0.48860251, abs=1e-8)
    assert x[8].item() == pytest.approx(0.54627422, abs=1e-8)
    assert x[13].item() == pytest.approx(0.45704580, abs=1e-8)
    assert x[15].item() == pytest.approx(-0.59004359, abs=1e-8)
    assert SHEncoding(4).out_dim == 16 and SHEncoding(2)(torch.randn(5, 3)).shape == (5, 4)


def test_sh_orthonormal_monte_carlo():
    gen = torch.Generator().manual_seed(0)
    d = torch.nn.functional.normalize(torch.randn(400_000, 3, generator=gen, dtype=torch.float64), dim=-1)
    y = sh_encode(d)  # (n, 16)
    gram = 4.0 * math.pi * (y.T @ y) / d.shape[0]  # integral over the sphere of Y_i Y_j
    torch.testing.assert_close(gram, torch.eye(16, dtype=torch.float64), atol=0.03, rtol=0.0)


def test_frequency_encoding():
    L = 4
    enc = FrequencyEncoding(L, in_dim=3, include_input=True)
    x = torch.tensor([[0.25, -0.5, 1.0]])
    out = enc(x)
    assert enc.out_dim == 3 * (1 + 2 * L) and out.shape == (1, 27)
    torch.testing.assert_close(out[0, :3], x[0])
    for k in range(L):
        s = out[0, 3 + 6 * k: 6 + 6 * k]
        c = out[0, 6 + 6 * k: 9 + 6 * k]
        torch.testing.assert_close(s, torch.sin(2.0**k * math.pi * x[0]))
        torch.testing.assert_close(c, torch.cos(2.0**k * math.pi * x[0]))
    assert out[0, 3].item() == pytest.approx(math.sin(math.pi / 4))
    batch = torch.randn(7, 5, 3)
    no_input = frequency_encode(batch, L, include_input=False)
    assert no_input.shape == (7, 5, 3 * 2 * L)
    torch.testing.assert_close(no_input, enc(batch)[..., 3:])


@pytest.mark.skipif(not _cpp_available(), reason=f"C++ extension unavailable: {hash_grid_fast.extension_error()}")
def test_cpp_nan_input_is_safe():
    enc = HashGridEncoding(HashGridConfig(**{**MIXED.__dict__, "backend": "cpp"}))
    x = torch.tensor([[float("nan"), 0.5, 0.5], [0.0, 0.5, 0.5]])
    out = enc(x)  # NaN is treated as 0 by the C++ kernel, never an out-of-range row
    assert torch.isfinite(out).all()


def test_extension_build_is_named_after_its_sources_and_flags(tmp_path):
    src = tmp_path / "a.cpp"
    src.write_text("int f() { return 1; }\n")
    name = native.build_name("hash_grid", [str(src)], ["-O3"])
    assert name.startswith("ppo_nerf_hash_grid_") and name.isidentifier()
    assert native.build_name("hash_grid", [str(src)], ["-O3"]) == name  # stable: built once per source
    assert native.build_name("hash_grid", [str(src)], ["-O2"]) != name  # other flags: another build
    other = tmp_path / "checkout2" / src.name
    other.parent.mkdir()
    other.write_bytes(src.read_bytes())
    assert native.build_name("hash_grid", [str(other)], ["-O3"]) != name  # another checkout: its own build
    src.write_text("int f() { return 2; }\n")
    assert native.build_name("hash_grid", [str(src)], ["-O3"]) != name  # another checkout's source: another build



def test_a_build_for_this_cpu_is_named_after_the_cpu_too(tmp_path, monkeypatch):
    """-march=native makes a binary for this CPU alone: a home shared with another machine must not load it."""
    src = tmp_path / "a.cpp"
    src.write_text("int f() { return 1; }\n")
    native_name = native.build_name("mlp", [str(src)], ["-march=native"])
    assert native_name != native.build_name("mlp", [str(src)], [])
    monkeypatch.setattr(native, "cpu_signature", lambda: "another CPU")
    assert native.build_name("mlp", [str(src)], ["-march=native"]) != native_name
    assert native.build_name("mlp", [str(src)], ["-O3"]) == native.build_name("mlp", [str(src)], ["-O3"])


def test_a_stale_build_lock_is_removed_and_a_fresh_one_kept(tmp_path, monkeypatch):
    """torch waits on the build folder's lock for as long as it exists: one left by a killed process
    would hang every later load, so a lock older than any build is removed (a young one is a build)."""
    import os
    import time

    import torch.utils.cpp_extension as ext

    monkeypatch.setattr(ext, "_get_build_directory", lambda name, verbose: str(tmp_path))
    lock = tmp_path / "lock"
    lock.touch()
    native.clear_stale_lock("x")
    assert lock.exists()
    old = time.time() - native.STALE_LOCK_SECONDS - 5
    os.utime(lock, (old, old))
    native.clear_stale_lock("x")
    assert not lock.exists()
    native.clear_stale_lock("x")  # no lock: nothing to do
