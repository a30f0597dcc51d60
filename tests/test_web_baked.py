"""The baked bundle (``export --format baked``): round trip, the distance grid, the reference march, errors."""

import json
import shutil

import pytest
import torch

from ppo_nerf.cli import main
from ppo_nerf.eval.metrics import psnr
from ppo_nerf.eval.render import render_view, single_camera
from ppo_nerf.pipeline import load_run
from ppo_nerf.web.bake import BakeConfig, chebyshev_distance, fibonacci_directions, voxel_size
from ppo_nerf.web.baked_bundle import export_baked_run, load_baked
from ppo_nerf.web.baked_render import march, render_baked
from ppo_nerf.web.bundle import BundleError, check_bundle, load_bundle, read_manifest

RES = 32
"""Voxels per side of the tests' baked grid (the tiny scene at 32x32 pixels)."""


@pytest.fixture(scope="module")
def baked(tiny_ppo_run, tmp_path_factory):
    out = tmp_path_factory.mktemp("baked") / "bundle"
    export_baked_run(tiny_ppo_run, out, BakeConfig(resolution=RES))
    return out


def test_manifest_and_sizes(baked):
    m = check_bundle(baked)
    assert m["kind"] == "baked" and m["sampler"]["modes"] == ["baked"] and m["field"]["resolution"] == RES
    t = m["tensors"]
    assert t["baked.voxels"]["shape"] == [RES, RES, RES, 4] and t["baked.voxels"]["dtype"] == "uint8"
    assert t["baked.voxels"]["nbytes"] == RES ** 3 * 4 and t["baked.alpha"]["shape"] == [256]
    assert (baked / "baked.js").is_file()
    assert "run" not in m["source"] and m["source"]["step"] > 0


def test_quantization_error_is_bounded(baked, tiny_ppo_run):
    """Every occupied voxel's colour and opacity are the field's, to half a step of 8 bits."""
    m, scene = load_baked(baked)
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    v = scene.voxels.view(RES, RES, RES, 4)
    occ = torch.nonzero(v[..., 3] > 0)[:200]
    assert len(occ) > 0
    centre = model.space.from_unit((occ.float() + 0.5) / RES)
    dirs = fibonacci_directions(m["field"]["directions"])
    with torch.no_grad():
        rgb = torch.stack([model.field(centre, dirs[j].expand(len(centre), 3))[1] for j in range(len(dirs))]).mean(0)
    got = v[occ[:, 0], occ[:, 1], occ[:, 2], :3].float() / 255
    assert (got - rgb).abs().max() <= 0.5 / 255 + 1e-4
    h = voxel_size(model, RES)
    s = 1.0 / RES / 2
    sub = torch.stack(torch.meshgrid(*[torch.tensor([0.5, 1.5]) * s] * 3, indexing="ij"), -1).view(-1, 3)
    u = (occ.float()[:, None, :] / RES + sub).reshape(-1, 3)
    with torch.no_grad():
        sigma = model.field.density(model.space.from_unit(u)).view(len(occ), -1).mean(1)
    a = v[occ[:, 0], occ[:, 1], occ[:, 2], 3].float() / 255
    assert (a - (1 - torch.exp(-sigma * h))).abs().max() <= 0.5 / 255 + 1e-4


def test_chebyshev_distance_matches_brute_force():
    g = torch.Generator().manual_seed(0)
    occ = torch.rand(9, 9, 9, generator=g) < 0.02
    occ[1, 2, 3] = True
    d = chebyshev_distance(occ).long()
    pts = torch.nonzero(occ)
    ijk = torch.stack(torch.meshgrid(*[torch.arange(9)] * 3, indexing="ij"), -1).view(-1, 1, 3)
    brute = (ijk - pts[None]).abs().amax(-1).amin(-1).view(9, 9, 9)
    assert torch.equal(d, brute)


def test_skipping_changes_nothing_but_the_fetches(baked):
    """The distance jumps (fast path) render what stepping through every voxel (D = 1 everywhere) renders."""
    m, scene = load_baked(baked)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 24, 20, m["camera"]["fov_x"])
    fast = render_baked(scene, cam, 0)
    empty = scene.voxels[:, 3] == 0
    scene.voxels[empty, 0] = 1
    plain = render_baked(scene, cam, 0)
    assert torch.allclose(fast["rgb"], plain["rgb"], atol=1e-6)
    assert fast["samples_per_ray"].sum() < plain["samples_per_ray"].sum()


def test_baked_render_is_close_to_the_field(baked, tiny_ppo_run):
    """The reference render of the baked grid against the neural bundle's render of the same camera."""
    m, scene = load_baked(baked)
    cam = single_camera(torch.tensor(m["camera"]["c2w"]).view(4, 4), 32, 32, m["camera"]["fov_x"])
    ours = render_baked(scene, cam, 0)["rgb"]
    _, model, _, _ = load_run(tiny_ppo_run, torch.device("cpu"))
    ref = render_view(model, cam, 0, model.space, scene.background)["rgb"]
    value = float(psnr(ours, ref))
    print(f"baked vs field {value:.2f} dB")
    assert value >= 20.0


def test_march_of_a_ray_that_misses(baked):
    _, scene = load_baked(baked)
    out = march(scene, torch.tensor([[0.0, 0.0, 50.0]]), torch.tensor([[0.0, 0.0, 1.0]]))
    assert int(out["samples"][0]) == 0 and torch.allclose(out["rgb"][0], scene.background)


def test_truncated_and_corrupt_baked_bundles_are_one_line_errors(baked, tmp_path, capsys):
    b = tmp_path / "b"
    shutil.copytree(baked, b)
    data = (b / "weights.bin").read_bytes()
    (b / "weights.bin").write_bytes(data[: len(data) // 2])
    with pytest.raises(BundleError, match="truncated"):
        load_baked(b)
    assert main(["view", "--bundle", str(b), "--no-browser", "--port", "0"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "weights.bin" in err and "Traceback" not in err
    flipped = bytearray(data)
    flipped[100] ^= 0xFF
    (b / "weights.bin").write_bytes(bytes(flipped))
    with pytest.raises(BundleError, match="SHA-256"):
        load_baked(b)
    m = json.loads((b / "manifest.json").read_text())
    m["field"]["resolution"] = RES * 2
    (b / "weights.bin").write_bytes(data)
    (b / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(BundleError, match="manifest.json: inconsistent"):
        load_baked(b)


def test_neural_loader_refuses_a_baked_bundle(baked):
    with pytest.raises(BundleError, match="baked bundle"):
        load_bundle(baked)
    assert read_manifest(baked)["kind"] == "baked"


def test_cli_export_baked(tiny_ppo_run, tmp_path, capsys):
    assert main(["export", "--run", str(tiny_ppo_run), "--output", str(tmp_path / "b"), "--format", "baked",
                 "--bake-resolution", "16"]) == 0
    assert "(u8)" in capsys.readouterr().out
    assert read_manifest(tmp_path / "b")["field"]["resolution"] == 16
