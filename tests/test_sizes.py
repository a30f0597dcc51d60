"""Sizes chosen per device (sizes.py): "auto" resolved once the device is known, CPU values as they
always were, numbers kept (on resume too), the render chunk "auto" in config.json and chosen by
each process that renders, and the flags that set them."""

import json

import pytest
import torch

from ppo_nerf import sizes
from ppo_nerf.cli import main
from ppo_nerf.configs import RunConfig, config_from_dict, config_to_dict, preset
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.pipeline import load_config, load_run

CPU, CUDA = torch.device("cpu"), torch.device("cuda")


def test_auto_on_a_cpu_is_what_the_presets_always_had():
    for name in ("ngp-occ", "ngp-uniform", "ppo-nerf", "ppo-nerf-paper"):
        t = sizes.training_sizes(preset(name), CPU).train
        assert (t.target_samples_per_step, t.max_rays, t.render_chunk) == (1 << 16, 1 << 14, "auto")
        assert sizes.render_chunk(preset(name), CPU) == 4096
    t = sizes.training_sizes(preset("nerf"), CPU).train
    assert (t.target_samples_per_step, t.max_rays, t.initial_rays, t.min_rays) == (1 << 15, 4096, 128, 64)
    assert sizes.render_chunk(preset("nerf"), CPU) == 4096


def test_auto_on_cuda_is_larger_and_numbers_are_kept():
    t = sizes.training_sizes(preset("ngp-occ"), CUDA).train  # no GPU needed: only the device's type is read
    assert (t.target_samples_per_step, t.max_rays) == (1 << 18, 1 << 18)
    assert sizes.render_chunk(preset("ngp-occ"), CUDA) == 1 << 18
    assert sizes.render_chunk(preset("nerf"), CUDA) == 1 << 14
    assert sizes.training_sizes(preset("nerf"), CUDA).train.max_rays == 4096
    cfg = preset("ngp-occ")
    cfg.train.target_samples_per_step, cfg.train.render_chunk = 1 << 16, 4096  # a config saved with numbers
    assert sizes.training_sizes(cfg, CUDA).train.target_samples_per_step == 1 << 16
    assert sizes.render_chunk(cfg, CUDA) == 4096
    assert sizes.for_device(cfg, CUDA, chunk=512).train.render_chunk == 512  # a command's --render-chunk
    assert preset("ngp-occ").train.target_samples_per_step == "auto"  # the caller's config is not changed


def test_bad_sizes_are_one_line_errors():
    cfg = preset("ngp-occ")
    cfg.train.max_rays = 0
    with pytest.raises(PPONeRFError, match="max_rays"):
        sizes.training_sizes(cfg, CPU)
    cfg = preset("ngp-occ")
    cfg.train.render_chunk = "big"
    with pytest.raises(PPONeRFError, match="render_chunk"):
        sizes.render_chunk(cfg, CPU)


def test_an_old_config_with_numbers_round_trips():
    old = config_to_dict(preset("ngp-occ"))
    old["train"].update(target_samples_per_step=65536, max_rays=16384, render_chunk=4096)
    cfg = config_from_dict(RunConfig, json.loads(json.dumps(old)))
    assert sizes.for_device(cfg, CUDA).train.render_chunk == 4096


def test_training_saves_the_numbers_and_a_resume_keeps_them(tiny_scene, tmp_path, capsys):
    run = tmp_path / "run"
    base = ["train", "--data", str(tiny_scene), "--preset", "ngp-uniform", "--device", "cpu",
            "--log2-hashmap-size", "12", "--max-steps", "2", "--output", str(run)]
    assert main(base + ["--samples-per-step", "4096"]) == 0
    t = load_config(run).train
    assert (t.target_samples_per_step, t.max_rays, t.render_chunk) == (4096, 1 << 14, "auto")
    log = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines()]
    assert {"target_samples_per_step": 4096, "max_rays": 1 << 14, "render_chunk": 4096} in [r.get("sizes") for r in log]
    capsys.readouterr()
    code = main(["train", "--resume", str(run), "--max-steps", "3", "--device", "cpu", "--samples-per-step", "8192"])
    assert code == 2 and "--samples-per-step" in capsys.readouterr().err
    assert main(["train", "--resume", str(run), "--max-steps", "3", "--device", "cpu", "--render-chunk", "1024"]) == 0
    t = load_config(run).train
    assert (t.target_samples_per_step, t.render_chunk) == (4096, 1024)  # the chunk may change: speed only
    assert load_run(run, CPU)[0].train.render_chunk == 1024
    assert load_run(run, CPU, render_chunk=256)[0].train.render_chunk == 256
    out = tmp_path / "e.json"
    assert main(["eval", "--run", str(run), "--output", str(out), "--device", "cpu", "--max-views", "1",
                 "--no-images", "--render-chunk", "300"]) == 0
    assert json.loads(out.read_text())["results"]["psnr"] > 0


def test_size_flags_reject_nonsense(capsys):
    for flags in (["--samples-per-step", "0"], ["--render-chunk", "lots"], ["--coarse-to-fine", "1.5"]):
        with pytest.raises(SystemExit) as e:
            main(["train", "--data", "x", "--preset", "ngp-occ", "--output", "y"] + flags)
        assert e.value.code == 2 and flags[0] in capsys.readouterr().err
