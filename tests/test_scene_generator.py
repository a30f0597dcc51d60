"""The procedural Blender-format scene: files, speed, transparency, depth maps, determinism."""

import json
import time

import numpy as np
import pytest
import torch

from ppo_nerf.data.cameras import camera_rays
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import read_image
from ppo_nerf.data.scene_generator import make_scene


@pytest.fixture(scope="module")
def scene(tmp_path_factory):
    out = tmp_path_factory.mktemp("scene")
    t0 = time.perf_counter()
    root = make_scene(out, n_train=60, n_val=5, n_test=10, resolution=64, seed=0)
    return root, time.perf_counter() - t0


def test_files_and_speed(scene):
    root, seconds = scene
    assert seconds < 20.0  # "a few seconds" on a quiet machine; generous for shared CPUs
    for split, n in (("train", 60), ("val", 5), ("test", 10)):
        meta = json.loads((root / f"transforms_{split}.json").read_text())
        assert meta["camera_angle_x"] == pytest.approx(0.6911112070083618)
        assert meta["depth_scale"] > 0 and len(meta["frames"]) == n
        for i in (0, n - 1):
            assert (root / split / f"r_{i}.png").is_file()
            assert (root / split / f"r_{i}_depth.png").is_file()
        ds = load_dataset(root, split)
        assert ds.images.shape == (n, 64, 64, 4)


def test_cameras_on_upper_hemisphere(scene):
    ds = load_dataset(scene[0], "train")
    pos = ds.cameras.c2w[:, :3, 3]
    torch.testing.assert_close(pos.norm(dim=-1), torch.full((60,), 4.0))
    assert (pos[:, 2] > 0).all()
    fwd = -ds.cameras.c2w[:, :3, 2]
    torch.testing.assert_close(fwd, -pos / 4.0, atol=1e-5, rtol=0)


def test_transparent_background_and_content(scene):
    ds = load_dataset(scene[0], "train")
    a = ds.images[..., 3]
    assert (a[:, 0, 0] == 0).all()  # corners are background
    assert 0.15 < float(a.mean()) < 0.8
    assert ((a > 0) & (a < 1)).any()  # anti-aliased edges
    rgb = ds.images[..., :3][a == 1]
    assert rgb.std(dim=0).min() > 0.1  # textured, several colours


def test_depth_maps_hit_the_object(scene):
    root = scene[0]
    meta = json.loads((root / "transforms_train.json").read_text())
    ds = load_dataset(root, "train")
    for i in (0, 7):
        raw = read_image(root / "train" / f"r_{i}_depth.png")[..., 0] * 65535.0
        depth = torch.from_numpy(raw / meta["depth_scale"]).reshape(-1)
        alpha = ds.images[i, ..., 3].reshape(-1)
        assert (depth[alpha == 0] == 0).all()
        full = alpha == 1
        assert full.sum() > 100
        o, d = camera_rays(ds.cameras, i)
        p = o[full] + depth[full, None].float() * d[full]
        assert (p.abs() <= 1.5).all()  # inside the scene box
        assert float(depth[full].min()) > 4.0 - 1.5 * 3 ** 0.5


def test_deterministic_and_seeded(tmp_path):
    a = make_scene(tmp_path / "a", n_train=2, n_val=1, n_test=1, resolution=16, seed=3)
    b = make_scene(tmp_path / "b", n_train=2, n_val=1, n_test=1, resolution=16, seed=3)
    c = make_scene(tmp_path / "c", n_train=2, n_val=1, n_test=1, resolution=16, seed=4)
    ia, ib, ic = (read_image(x / "train" / "r_0.png") for x in (a, b, c))
    np.testing.assert_array_equal(ia, ib)
    assert not np.array_equal(ia, ic)
    va = json.loads((a / "transforms_val.json").read_text())["frames"][0]["transform_matrix"]
    ta = json.loads((a / "transforms_train.json").read_text())["frames"][0]["transform_matrix"]
    assert va != ta  # splits hold different views
