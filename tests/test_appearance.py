"""Per-image appearance embeddings (NeRF-W): the hash-grid field's colour MLP reads a learned code
per training image; the density does not. Rays of no training image get the mean code, which the
web export folds into the colour MLP's first bias, so the bundle's format does not change."""

import json
import os
import signal
from pathlib import Path

import pytest
import torch

from ppo_nerf.checkpoints import list_checkpoints
from ppo_nerf.cli import main
from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.encodings.spherical_harmonics import sh_encode
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.engine.trainer import train
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig
from ppo_nerf.pipeline import load_config, load_run
from ppo_nerf.space import SceneSpace
from ppo_nerf.web.bundle import load_bundle, read_manifest
from ppo_nerf.web.export import export_run

STEPS = 16
DIM = 8
IMAGES = 5


def _field(dim: int = 4, images: int = IMAGES, seed: int = 0) -> NGPField:
    torch.manual_seed(seed)
    space = SceneSpace(torch.tensor([[-1.0, -1.0, -1.0], [1.0, 1.0, 1.0]]))
    cfg = NGPFieldConfig(grid=HashGridConfig(log2_hashmap_size=12, max_resolution=64), precision="fp32",
                         appearance_dim=dim, appearance_images=images)
    field = NGPField(cfg, space)
    if field.appearance is not None:  # trained-looking codes, far apart (a fresh field's are all zero)
        torch.nn.init.normal_(field.appearance.weight, std=0.5)
    return field


def _points(n_rays: int = 3, per_ray: int = 4, seed: int = 1):
    g = torch.Generator().manual_seed(seed)
    x = torch.rand(n_rays * per_ray, 3, generator=g) * 1.6 - 0.8  # (N, 3) inside the box
    d = torch.nn.functional.normalize(torch.randn(n_rays, 3, generator=g), dim=-1)  # (R, 3)
    return x, d, torch.arange(n_rays).repeat_interleave(per_ray)  # ray_indices (N,)


@torch.no_grad()
def test_the_code_changes_the_colour_and_not_the_density():
    field = _field()
    x, d, ri = _points()
    sigma_a, rgb_a = field(x, d, ri, camera_indices=torch.tensor([0, 1, 2]))
    sigma_b, rgb_b = field(x, d, ri, camera_indices=torch.tensor([3, 4, 0]))
    assert torch.equal(sigma_a, sigma_b) and torch.equal(sigma_a, field.density(x))
    assert (rgb_a - rgb_b).abs().max() > 1e-3
    same = ri == 2  # ray 2 is image 2 in a and image 0 in b; rays 0 and 1 differ
    assert not torch.allclose(rgb_a[same], rgb_b[same])


def test_the_density_gets_no_gradient_through_the_code():
    field = _field()
    x, d, ri = _points()
    sigma, _ = field(x, d, ri, camera_indices=torch.tensor([0, 1, 2]))
    sigma.sum().backward()
    assert field.appearance.weight.grad is None or not field.appearance.weight.grad.any()


@torch.no_grad()
def test_rays_without_camera_indices_get_the_mean_code():
    field = _field()
    x, d, ri = _points()
    _, rgb = field(x, d, ri)
    sigma, geo = field._geometry(x)
    mean = field.appearance.weight.mean(0)  # (appearance_dim,)
    inp = torch.cat([sh_encode(d, field.cfg.sh_degree)[ri], mean.expand(len(x), -1), geo], -1)
    assert torch.allclose(rgb, torch.sigmoid(field.color_mlp(inp)), atol=1e-6)
    # the same as a training image whose code is the mean
    wider = _field(images=IMAGES + 1)
    wider.load_state_dict({**field.state_dict(),
                           "appearance.weight": torch.cat([field.appearance.weight, mean[None]])})
    _, rgb_mean_image = wider(x, d, ri, camera_indices=torch.full((len(d),), IMAGES))
    assert torch.allclose(rgb, rgb_mean_image, atol=1e-6)


@torch.no_grad()
def test_the_folded_colour_mlp_is_the_mean_code_and_the_plain_shape():
    field = _field()
    x, d, ri = _points()
    _, rgb = field(x, d, ri)
    _, geo = field._geometry(x)
    folded = field.color_mlp_folded()
    rgb_folded = torch.sigmoid(folded(torch.cat([sh_encode(d, field.cfg.sh_degree)[ri], geo], -1)))
    assert torch.allclose(rgb, rgb_folded, atol=1e-6)
    plain = _field(dim=0)
    assert [p.shape for p in folded.parameters()] == [p.shape for p in plain.color_mlp.parameters()]
    assert plain.color_mlp_folded() is plain.color_mlp


def test_off_by_default_the_field_is_the_plain_one():
    field = _field(dim=0, images=0)
    assert field.appearance is None and field.appearance_parameters() == []
    assert not any(k.startswith("appearance") for k in field.state_dict())
    assert field.color_mlp[0].in_features == field.cfg.sh_degree ** 2 + field.cfg.geo_feat_dim
    with pytest.raises(ValueError, match="appearance_images"):
        _field(dim=4, images=0)


def test_rays_carry_their_images(tiny_scene):
    data = load_dataset(str(tiny_scene), "train", 1)
    space = SceneSpace(data.aabb)
    rays, _ = PixelSampler(data, torch.device("cpu"))(64, space, generator=torch.Generator().manual_seed(0))
    assert rays.camera_indices.dtype == torch.long and rays.camera_indices.shape == (64,)
    assert 0 <= int(rays.camera_indices.min()) and int(rays.camera_indices.max()) < len(data)
    assert torch.equal(rays[10:20].camera_indices, rays.camera_indices[10:20])
    assert torch.equal(rays.to("cpu").camera_indices, rays.camera_indices)
    assert space.ray_bundle(rays.origins, rays.directions).camera_indices is None


def _config(small_config, scene: Path, steps: int = STEPS):
    # the PPO agent updates (its evaluation of every bin reads the codes too) and a checkpoint at 5
    return small_config("ppo-nerf", scene, steps, **{"model.ngp.appearance_dim": DIM, "train.checkpoint_every": 5,
                                                     "model.sampler.ppo.rollout_rays": 64})


@pytest.fixture(scope="module")
def appearance_run(tiny_scene, tmp_path_factory) -> Path:
    from conftest import shrink_config

    run = tmp_path_factory.mktemp("appearance_run")
    train(_config(shrink_config, tiny_scene), run, quiet=True)
    return run


def test_training_learns_the_codes_and_saves_their_number(appearance_run, tiny_scene):
    n_train = len(load_dataset(str(tiny_scene), "train", 1))
    ngp = json.loads((appearance_run / "config.json").read_text())["model"]["ngp"]
    assert ngp["appearance_dim"] == DIM and ngp["appearance_images"] == n_train
    state = torch.load(list_checkpoints(appearance_run)[-1], weights_only=True)
    codes = state["model"]["field.appearance.weight"]
    assert codes.shape == (n_train, DIM) and codes.abs().max() > 0  # they start at zero
    groups = state["train_state"]["optimizer"]["param_groups"]
    assert [g.get("name") for g in groups] == ["grid", "mlp", "appearance"]
    assert groups[-1]["weight_decay"] == 0.0
    _, model, step, _ = load_run(appearance_run, torch.device("cpu"))  # rebuilt from config.json alone
    assert step == STEPS and model.field.appearance.weight.shape == (n_train, DIM)


def test_resume_continues_exactly(tiny_scene, tmp_path, small_config, capsys):
    whole, split = tmp_path / "whole", tmp_path / "split"
    train(_config(small_config, tiny_scene), whole, quiet=True)

    def interrupt(step, model):  # as a user would, mid-run (test_resume.py's way)
        if step == 7:
            os.kill(os.getpid(), signal.SIGINT)

    first = train(_config(small_config, tiny_scene), split, quiet=True, on_step=interrupt)
    assert first["stopped_by"] == "SIGINT" and first["steps"] == 7
    assert main(["train", "--resume", str(split), "--device", "cpu"]) == 0
    capsys.readouterr()
    assert [s["from_step"] for s in load_config(split).sessions] == [0, 7]
    a = torch.load(list_checkpoints(whole)[-1], weights_only=True)["model"]
    b = torch.load(list_checkpoints(split)[-1], weights_only=True)["model"]
    assert a.keys() == b.keys() and "field.appearance.weight" in a
    for k in a:
        if a[k].is_floating_point():
            assert torch.allclose(a[k], b[k], rtol=1e-6, atol=1e-7), k
        else:
            assert torch.equal(a[k], b[k]), k


def test_eval_and_render_of_the_run(appearance_run, tmp_path, capsys):
    out = tmp_path / "metrics.json"
    assert main(["eval", "--run", str(appearance_run), "--output", str(out), "--device", "cpu", "--max-views", "1",
                 "--no-images"]) == 0
    assert json.loads(out.read_text())
    png = tmp_path / "view.png"
    assert main(["render", "--run", str(appearance_run), "--output", str(png), "--device", "cpu"]) == 0
    assert png.stat().st_size > 0
    capsys.readouterr()


@torch.no_grad()
def test_export_folds_the_mean_code(appearance_run, tmp_path):
    bundle = tmp_path / "bundle"
    export_run(appearance_run, bundle, precision="f16")
    manifest = read_manifest(bundle)
    _, model, _, _ = load_run(appearance_run, torch.device("cpu"))
    _, bm = load_bundle(bundle)
    field = model.field
    plain = NGPField(NGPFieldConfig(**{**vars(field.cfg), "appearance_dim": 0, "appearance_images": 0}), field.space)
    assert [p.shape for p in bm.field.parameters()] == [p.shape for p in plain.parameters()]
    assert manifest["field"]["color_mlp"] == ["field.color_mlp.0", "field.color_mlp.2", "field.color_mlp.4"]
    # the bundle's colour MLP on the PyTorch field's own inputs: the model's held-out colour (f16 weights)
    x, d, ri = _points(n_rays=16, per_ray=8)
    _, rgb = field(x, d, ri)
    _, geo = field._geometry(x)
    inp = torch.cat([sh_encode(d, field.cfg.sh_degree)[ri], geo], -1)
    assert torch.allclose(torch.sigmoid(bm.field.color_mlp(inp)), rgb, atol=5e-3)
    assert torch.allclose(torch.sigmoid(field.color_mlp_folded()(inp)), rgb, atol=1e-6)
