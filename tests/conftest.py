"""Shared pytest fixtures."""

import os
from pathlib import Path

import pytest


def find_lego() -> Path:
    """Where the NeRF-synthetic lego scene is expected: $PPO_NERF_DATA/lego, else ../shared/data/lego."""
    env = os.environ.get("PPO_NERF_DATA")
    if env:
        return Path(env) / "lego"
    return Path(__file__).resolve().parents[1].parent / "shared" / "data" / "lego"


@pytest.fixture
def lego_path() -> Path:
    """The lego dataset folder; skips the test where it is absent."""
    path = find_lego()
    if not (path / "transforms_train.json").is_file():
        pytest.skip(f"lego data not found at {path} (set PPO_NERF_DATA to the folder containing lego)")
    return path


@pytest.fixture(scope="session")
def tiny_scene(tmp_path_factory) -> Path:
    """A small procedural scene (32x32, 24 train views), made once per test session."""
    from ppo_nerf.data.scene_generator import make_scene

    return make_scene(tmp_path_factory.mktemp("scene"), n_train=24, n_val=2, n_test=3, resolution=32, seed=0)


@pytest.fixture(scope="session")
def tiny_ppo_run(tiny_scene, tmp_path_factory) -> Path:
    """A ppo-nerf run trained for 60 steps on the tiny scene (hash table T=2^14), made once per session."""
    from ppo_nerf.configs import preset
    from ppo_nerf.training import train

    cfg = preset("ppo-nerf")
    cfg.data, cfg.device, cfg.seed = str(tiny_scene), "cpu", 0
    cfg.model.ngp.grid.log2_hashmap_size = 14
    cfg.train.max_steps = 60
    run = tmp_path_factory.mktemp("ppo_run")
    train(cfg, run, quiet=True)
    return run
