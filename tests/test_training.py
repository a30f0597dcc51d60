"""Each preset trains a few steps; a short run beats a PSNR floor; runs evaluate and render."""

import json

import pytest
import torch

from ppo_nerf.configs import PRESETS, RunConfig, config_from_dict, config_to_dict
from ppo_nerf.engine.trainer import train
from ppo_nerf.eval.evaluate import evaluate
from ppo_nerf.eval.render import render
from ppo_nerf.checkpoints import list_checkpoints
from ppo_nerf.pipeline import load_run


@pytest.mark.parametrize("name", ["ngp-occ", "ngp-uniform", "nerf"])
def test_each_preset_trains_a_few_steps(tiny_scene, tmp_path, name, small_config):
    nerf = {"train.target_samples_per_step": 1 << 11, "train.initial_rays": 8, "train.min_rays": 8}
    cfg = small_config(name, tiny_scene, 4, **(nerf if name == "nerf" else {}))
    summary = train(cfg, tmp_path / name, quiet=True)
    assert summary["steps"] == 4
    ckpts = list_checkpoints(tmp_path / name)
    assert len(ckpts) == 1
    state = torch.load(ckpts[-1], weights_only=True)
    assert state["step"] == 4
    saved = json.loads((tmp_path / name / "config.json").read_text())
    assert json.loads(json.dumps(config_to_dict(config_from_dict(RunConfig, saved)))) == saved
    assert (tmp_path / name / "train_log.jsonl").is_file()
    assert any(p.name.startswith("events.out.tfevents") for p in (tmp_path / name).iterdir())


def test_short_run_beats_psnr_floor_and_evaluates(tiny_scene, tmp_path, small_config):
    cfg = small_config("ngp-occ", tiny_scene, 300)
    cfg.train.checkpoint_every = 100
    summary = train(cfg, tmp_path / "run", quiet=True)
    # The background alone scores about 7.5 dB on this scene.
    assert summary["final_val_psnr"] > 17.0, summary

    report = evaluate(tmp_path / "run", tmp_path / "eval" / "test.json", device="cpu", quiet=True)
    on_disk = json.loads((tmp_path / "eval" / "test.json").read_text())
    assert on_disk == json.loads(json.dumps(report))
    res = report["results"]
    for key in ("psnr", "psnr_std", "ssim", "ssim_std", "lpips", "lpips_std", "lpips_net",
                "lpips_unavailable_reason", "samples_per_ray", "render_seconds_per_image", "peak_memory_mb"):
        assert key in res
    assert res["psnr"] > 16.5
    assert 0.5 < res["ssim"] <= 1.0
    assert res["lpips"] is not None or res["lpips_unavailable_reason"]
    # The occupancy grid culls most of the 192 candidates on this mostly empty scene.
    assert 0 < res["samples_per_ray"] < 100
    assert len(report["per_image"]) == 3 and report["per_image"][0]["name"] == "r_0"
    assert (tmp_path / "eval" / "test_images" / "r_0.png").is_file()
    assert (tmp_path / "eval" / "test_images" / "r_0_error.png").is_file()

    # keep_checkpoints=2: older ones are pruned
    assert [p.name for p in list_checkpoints(tmp_path / "run")] == ["step-000000200.ckpt", "step-000000300.ckpt"]
    _, model, step, _ = load_run(tmp_path / "run", torch.device("cpu"))
    assert step == 300 and not model.training

    png = render(tmp_path / "run", tmp_path / "one.png", device="cpu", c2w=" ".join(
        str(v) for v in torch.tensor(json.loads((tmp_path / "run" / "scene.json").read_text())["first_c2w"]).flatten().tolist()),
        width=24, height=16, fov_x=0.7, quiet=True)
    import imageio.v2 as imageio

    assert imageio.imread(png).shape == (16, 24, 3)
    mp4 = render(tmp_path / "run", tmp_path / "orbit.mp4", device="cpu", n_frames=3, quiet=True)
    assert mp4.stat().st_size > 1000


def test_max_time_stops_and_saves(tiny_scene, tmp_path, small_config):
    cfg = small_config("ngp-uniform", tiny_scene, 10 ** 9)
    cfg.train.max_time = 3.0
    summary = train(cfg, tmp_path / "run", quiet=True)
    assert 0 < summary["steps"] < 10 ** 9
    assert summary["train_seconds"] < 15.0
    assert list_checkpoints(tmp_path / "run")


def test_presets_exist():
    assert {"ngp-occ", "ngp-uniform", "nerf"} <= set(PRESETS)


def test_a_room_trains_unbounded_and_a_blender_scene_bounded(tiny_environment_run, tiny_ppo_run, tmp_path):
    room = json.loads((tiny_environment_run / "config.json").read_text())["model"]
    assert room["unbounded"] is True
    assert json.loads((tiny_ppo_run / "config.json").read_text())["model"]["unbounded"] is False
    _, model, _, _ = load_run(tiny_environment_run, torch.device("cpu"))
    # the model's box is the room's inner box (aabb_scale 4: half-size 1.5 of the scene box's 6)
    assert torch.allclose(model.space.aabb, torch.tensor([[-1.5] * 3, [1.5] * 3]))
    assert model.space.unbounded and model.grid.space is model.space
    report = evaluate(tiny_environment_run, tmp_path / "room.json", device="cpu", quiet=True)
    assert report["results"]["psnr"] > 8.0 and report["results"]["samples_per_ray"] > 0


def test_unbounded_nerf_is_a_clear_error(tmp_path, small_config):
    from ppo_nerf.data.scene_generator import make_environment_scene
    from ppo_nerf.errors import TrainingError

    scene = make_environment_scene(tmp_path / "room", n_views=8, resolution=16)
    cfg = small_config("nerf", scene, 1)
    cfg.model.unbounded = True
    with pytest.raises(TrainingError, match="unbounded scene needs the hash-grid field"):
        train(cfg, tmp_path / "run", quiet=True)
    cfg.model.unbounded = None  # chosen from the data: the original NeRF stays in the scene box
    from ppo_nerf.pipeline import fit_to_scene
    from ppo_nerf.data.dataset import load_dataset

    data = load_dataset(scene, "train")
    fitted, box = fit_to_scene(cfg, data)
    assert torch.equal(box, data.aabb) and fitted.model.unbounded is False
    assert cfg.model.unbounded is None  # the caller's config is not written to
