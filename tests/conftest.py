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


def shrink_config(name: str, data: Path, steps: int, **overrides):
    """Preset ``name`` shrunk to test size on ``data``: CPU, ``steps`` steps, T=2^14 hash tables, a
    32^3 occupancy grid, T=2^12 proposal grids, 2^13 samples per step from 128 rays, a log line
    every 5 steps, PPO rollouts of 256 rays and fp32 MLPs. ``overrides`` set dotted config paths, e.g. ``{"train.min_rays": 8}``
    (pass them as ``**{"train.min_rays": 8}``)."""
    from ppo_nerf.configs import preset

    cfg = preset(name)
    cfg.data, cfg.device = str(data), "cpu"
    cfg.train.max_steps = steps
    cfg.train.log_every = 5
    cfg.train.target_samples_per_step = 1 << 13
    cfg.train.initial_rays = 128
    cfg.model.ngp.grid.log2_hashmap_size = 14
    cfg.model.sampler.occupancy.resolution = 32
    cfg.model.sampler.ppo.occupancy.resolution = 32
    cfg.model.sampler.ppo.rollout_rays = 256
    cfg.model.sampler.proposal.log2_hashmap_size = 12
    # fp32 on every machine, so tests alike with and without bf16 units (test_precision trains bf16)
    cfg.model.ngp.precision = "fp32"
    for path, value in overrides.items():
        *parents, leaf = path.split(".")
        obj = cfg
        for p in parents:
            obj = getattr(obj, p)
        if not hasattr(obj, leaf):
            raise AttributeError(f"small_config: no config field {path}")
        setattr(obj, leaf, value)
    return cfg


@pytest.fixture
def small_config():
    """``small_config(name, data, steps, **overrides)``: a preset at test size (``shrink_config``)."""
    return shrink_config


@pytest.fixture(scope="session")
def tiny_ppo_run(tiny_scene, tmp_path_factory) -> Path:
    """A ppo-nerf run trained for 60 steps on the tiny scene, made once per session."""
    from ppo_nerf.engine.trainer import train

    run = tmp_path_factory.mktemp("ppo_run")
    train(shrink_config("ppo-nerf", tiny_scene, 60), run, quiet=True)
    return run


@pytest.fixture(scope="session")
def tiny_bundles(tiny_ppo_run, tmp_path_factory) -> dict:
    """``tiny_ppo_run`` exported once per session at each precision: {"q8": BUNDLE, "f16": BUNDLE}. Copy one
    before breaking it."""
    from ppo_nerf.web.export import PRECISIONS, export_run

    out = tmp_path_factory.mktemp("bundles")
    for precision in PRECISIONS:
        export_run(tiny_ppo_run, out / precision, precision=precision)
    return {precision: out / precision for precision in PRECISIONS}


@pytest.fixture(scope="session")
def tiny_environment_run(tmp_path_factory) -> Path:
    """A ppo-nerf run of 40 steps on a small room scene (``make-scene --environment``, 32x32, 16 views):
    unbounded, chosen from its ``aabb_scale`` 4. Made once per session."""
    from ppo_nerf.data.scene_generator import make_environment_scene
    from ppo_nerf.engine.trainer import train

    scene = make_environment_scene(tmp_path_factory.mktemp("room"), n_views=16, resolution=32, seed=0)
    run = tmp_path_factory.mktemp("room_run")
    train(shrink_config("ppo-nerf", scene, 40), run, quiet=True)
    return run


@pytest.fixture(scope="session")
def tiny_proposal_run(tmp_path_factory) -> Path:
    """An ngp-prop run of 40 steps on the small room scene (unbounded), made once per session."""
    from ppo_nerf.data.scene_generator import make_environment_scene
    from ppo_nerf.engine.trainer import train

    scene = make_environment_scene(tmp_path_factory.mktemp("prop_room"), n_views=16, resolution=32, seed=0)
    run = tmp_path_factory.mktemp("prop_run")
    train(shrink_config("ngp-prop", scene, 40), run, quiet=True)
    return run
