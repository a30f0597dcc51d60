"""The procedural Blender-format scene: files, speed, transparency, depth maps, determinism; and the same object
in a textured room (make-scene --environment), written as an opaque instant-ngp dataset."""

import json
import math
import time

import numpy as np
import pytest
import torch

from ppo_nerf.data.cameras import camera_rays
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import read_image
from ppo_nerf.data.environment import ROOM_HI, ROOM_LO
from ppo_nerf.data.scene_generator import ENVIRONMENT_FOV_X, make_environment_scene, make_scene, ray_trace_view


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


# ----------------------------------------------------------------------------- in a room (--environment)


@pytest.fixture(scope="module")
def room(tmp_path_factory):
    return make_environment_scene(tmp_path_factory.mktemp("room"), n_views=10, resolution=48, seed=0)


def test_environment_scene_is_an_opaque_instant_ngp_dataset(room):
    meta = json.loads((room / "transforms.json").read_text())
    assert meta["aabb_scale"] == 4 and len(meta["frames"]) == 10 and meta["w"] == meta["h"] == 48
    assert sorted(p.name for p in (room / "images").iterdir()) == sorted(f"r_{i}.png" for i in range(10))
    ds = load_dataset(room, "all")
    assert ds.images.shape == (10, 48, 48, 4)
    assert bool((ds.images[..., 3] == 1).all())  # no transparent background: every pixel hits the object or the room
    torch.testing.assert_close(ds.aabb, torch.tensor([[-6.0] * 3, [6.0] * 3]))  # 1.5 * aabb_scale: holds the room
    assert (np.asarray(ROOM_LO) > -6).all() and (np.asarray(ROOM_HI) < 6).all()
    assert [len(load_dataset(room, s)) for s in ("train", "test")] == [8, 2]  # every 8th frame: 0 and 8
    assert float(ds.cameras.fx[0]) == pytest.approx(24 / math.tan(math.pi / 6), rel=1e-5)  # 60 degrees


def test_environment_cameras_spiral_up_around_the_object(room):
    ds = load_dataset(room, "all")
    pos = ds.cameras.c2w[:, :3, 3]
    torch.testing.assert_close(pos.norm(dim=-1), torch.full((10,), 4.0))
    torch.testing.assert_close(-ds.cameras.c2w[:, :3, 2], -pos / 4.0, atol=1e-5, rtol=0)  # looking at the origin
    assert bool((pos[1:, 2] > pos[:-1, 2]).all())  # rising
    az = torch.atan2(pos[:, 1], pos[:, 0])
    step = torch.remainder(az[1:] - az[:-1], 2 * math.pi)
    assert float(step.max() - step.min()) < 1e-4  # an even turn from one view to the next


def test_environment_walls_are_textured_and_depth_reaches_them(room):
    ds = load_dataset(room, "all")
    meta = json.loads((room / "transforms.json").read_text())
    for i in (0, 9):
        depth = read_image(room / "depth" / f"r_{i}.png")[..., 0].reshape(-1) * 65535.0 / meta["depth_scale"]
        assert (depth > 0).all()
        o, d = camera_rays(ds.cameras, i)
        p = (o + torch.from_numpy(depth)[:, None].float() * d).numpy()
        assert (p >= ROOM_LO - 0.05).all() and (p <= ROOM_HI + 0.05).all()
        # the room: where the same view without it is transparent
        alone, _ = ray_trace_view(ds.cameras.c2w[i], 48, ENVIRONMENT_FOV_X)
        walls = alone[..., 3].reshape(-1) == 0
        assert walls.mean() > 0.3
        rgb = ds.images[i, ..., :3].reshape(-1, 3)[torch.from_numpy(walls)]
        assert float(rgb.std(dim=0).min()) > 0.1  # detail, not a flat wall
        # detail at the pixel scale too: neighbouring pixels differ
        grey = ds.images[i, ..., :3].mean(-1)
        assert float((grey[:, 1:] - grey[:, :-1]).abs().mean()) > 0.02


def test_environment_scene_is_seeded(tmp_path):
    a, b, c = (make_environment_scene(tmp_path / name, n_views=2, resolution=32, seed=seed)
               for name, seed in (("a", 0), ("b", 0), ("c", 1)))
    ia, ib, ic = (read_image(x / "images" / "r_0.png") for x in (a, b, c))
    np.testing.assert_array_equal(ia, ib)
    assert not np.array_equal(ia, ic)  # the spiral starts at another azimuth


def test_make_scene_cli_default_and_environment(tmp_path, capsys):
    from ppo_nerf.cli import main

    assert main(["make-scene", "--output", str(tmp_path / "plain"), "--views", "2"]) == 0
    assert load_dataset(tmp_path / "plain", "train").images.shape == (2, 64, 64, 4)  # Blender, 64 px as before
    assert not (tmp_path / "plain" / "transforms.json").exists()
    assert main(["make-scene", "--environment", "--output", str(tmp_path / "room"), "--views", "3",
                 "--resolution", "32"]) == 0
    assert "3 views in a room, 32x32" in capsys.readouterr().out
    assert load_dataset(tmp_path / "room", "all").images.shape == (3, 32, 32, 4)
    assert not (tmp_path / "room" / "transforms_train.json").exists()
