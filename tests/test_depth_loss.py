"""The depth loss on rays of known depth (losses.line_of_sight_loss), the depth maps it reads and the
sparse ones process-data writes (capture/sparse_depth.py; its agreement with the truth is in
test_process_data.py)."""

import json

import numpy as np
import torch

from ppo_nerf.capture.sparse_depth import depth_map, depth_scale
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.losses import line_of_sight_loss
from ppo_nerf.rays import RaySamples


def test_line_of_sight_loss_is_the_weight_away_from_the_known_surface():
    g = torch.Generator().manual_seed(0)
    n_rays, k, first, margin = 6, 10, 2, 0.05
    edges = torch.sort(torch.rand(n_rays, k + 1, generator=g) * 5, 1).values
    w = torch.rand(n_rays, k, generator=g) / k
    depth = 1.0 + 3.0 * torch.rand(n_rays - first, generator=g)
    samples = RaySamples(torch.arange(n_rays).repeat_interleave(k), edges[:, :-1].reshape(-1), edges[:, 1:].reshape(-1),
                         n_rays)
    got = line_of_sight_loss(samples, w.reshape(-1), depth, first, margin)
    brute = []
    for r in range(first, n_rays):
        d = float(depth[r - first])
        brute.append(sum(float(w[r, i]) for i in range(k)
                         if edges[r, i + 1] <= d * (1 - margin) or edges[r, i] >= d * (1 + margin)))
    torch.testing.assert_close(got, torch.tensor(np.mean(brute), dtype=torch.float32))
    # all the weight in the interval holding the surface: nothing to pay
    one = torch.zeros(1, 3)
    one[0, 1] = 1.0
    s = RaySamples(torch.zeros(3, dtype=torch.long), torch.tensor([0.0, 1.9, 2.2]), torch.tensor([1.9, 2.2, 4.0]), 1)
    assert float(line_of_sight_loss(s, one.reshape(-1), torch.tensor([2.0]), 0, 0.03)) == 0.0


def test_sparse_maps_hold_subpixel_positions(tmp_path):
    """A map 4x its image's size (process-data's) gives each point its position to a quarter pixel."""
    from ppo_nerf.capture.sparse_depth import SUBPIXELS
    from ppo_nerf.data.images import write_png

    (tmp_path / "images").mkdir()
    (tmp_path / "depth").mkdir()
    write_png(tmp_path / "images" / "a.png", np.zeros((6, 8, 3), dtype=np.uint8))
    xy = np.array([[1.3, 2.6], [7.9, 0.1]]) * SUBPIXELS
    write_png(tmp_path / "depth" / "a.png", np.round(depth_map(xy, np.array([2.0, 3.0]), (32, 24)) * 1000).astype(np.uint16))
    meta = {"fl_x": 10.0, "aabb_scale": 4, "depth_scale": 1000.0,
            "frames": [{"file_path": "images/a.png", "depth_file_path": "depth/a.png",
                        "transform_matrix": np.eye(4).tolist()}]}
    (tmp_path / "transforms.json").write_text(json.dumps(meta))
    pts = load_dataset(tmp_path, "all", depth=True).depths[0]
    order = torch.argsort(pts[:, 2])
    torch.testing.assert_close(pts[order], torch.tensor([[1.375, 2.625, 2.0], [7.875, 0.125, 3.0]]))


def test_depth_map_keeps_the_nearest_point_of_each_pixel():
    xy = np.array([[0.5, 0.5], [0.7, 0.2], [3.2, 1.9], [10.0, 10.0]])
    d = np.array([2.0, 1.5, 4.0, 9.0])
    m = depth_map(xy, d, (4, 3))
    assert m.shape == (3, 4) and m[0, 0] == 1.5 and m[1, 3] == 4.0 and m[2, 3] == 9.0  # off the image: clamped
    assert int((m > 0).sum()) == 3
    assert depth_scale([np.array([1.0, 3.0])]) == 5000.0  # 0.2 mm steps when they fit
    assert depth_scale([np.array([100.0])]) * 100.0 <= 65535
    from ppo_nerf.capture.sparse_depth import subpixels

    assert subpixels((480, 270)) == 4 and subpixels((1000, 563)) == 2 and subpixels((2736, 1540)) == 1


def test_true_depth_maps_load_downscale_and_feed_depth_rays(tmp_path):
    from ppo_nerf.data.scene_generator import make_environment_scene

    scene = make_environment_scene(tmp_path / "room", n_views=4, resolution=32, seed=0)
    assert load_dataset(scene, "train").depths is None  # read only where asked
    full = load_dataset(scene, "train", depth=True)
    assert len(full.depths) == len(full) and all(d.shape == (32 * 32, 3) for d in full.depths)  # the room: opaque
    assert bool((full.depths[0][:, 2] > 0).all())
    torch.testing.assert_close(full.depths[0][:2, :2], torch.tensor([[0.5, 0.5], [1.5, 0.5]]))  # pixel centres
    half = load_dataset(scene, "train", 2, depth=True)  # every position kept, in the smaller image's pixels
    torch.testing.assert_close(half.depths[0][:, :2], full.depths[0][:, :2] / 2)
    pixels = PixelSampler(full, torch.device("cpu"))
    from ppo_nerf.space import SceneSpace

    rays, rgba, depth = pixels.depth_rays(64, SceneSpace(full.inner_aabb, True))
    assert len(rays) == 64 and rgba.shape == (64, 4) and bool((depth > 0).all()) and rays.camera_indices is not None


def test_training_with_the_depth_loss_saves_it_and_says_so_without_depth(tiny_scene, tmp_path, small_config, capsys):
    from ppo_nerf.data.scene_generator import make_environment_scene
    from ppo_nerf.engine.trainer import train

    scene = make_environment_scene(tmp_path / "room", n_views=8, resolution=32, seed=0)
    summary = train(small_config("ngp-capture", scene, 6), tmp_path / "run", quiet=True)
    assert summary["steps"] == 6 and np.isfinite(summary["final_val_psnr"])
    saved = json.loads((tmp_path / "run" / "config.json").read_text())
    assert saved["train"]["depth_loss"] == 0.1 and saved["method"] == "ngp-capture"
    assert saved["train"]["lr_final_factor"] == 0.3  # a capture's colour forms late (docs/captures.md)
    assert saved["train"]["distortion_loss"] == 0.0 and saved["model"]["ngp"]["coarse_to_fine"] == 0.5
    assert saved["train"]["chroma_loss"] == 0.0
    # Blender data names no depth maps here: the run trains without the loss and says so
    train(small_config("ngp-capture", tiny_scene, 2), tmp_path / "run2")
    assert "has no depth maps" in capsys.readouterr().err


def test_train_without_preset_picks_the_default_for_the_data(tiny_scene, tmp_path, capsys):
    from ppo_nerf.cli import main
    from ppo_nerf.commands import default_preset
    from ppo_nerf.data.scene_generator import make_environment_scene

    room = make_environment_scene(tmp_path / "room", n_views=4, resolution=16, seed=0)
    assert default_preset(room)[0] == "ngp-capture" and default_preset(tiny_scene)[0] == "ngp-occ"
    code = main(["train", "--data", str(tiny_scene), "--max-steps", "1", "--device", "cpu",
                 "--log2-hashmap-size", "12", "--output", str(tmp_path / "run")])
    assert code == 0 and "training ngp-occ (a bounded scene" in capsys.readouterr().err
    assert json.loads((tmp_path / "run" / "config.json").read_text())["method"] == "ngp-occ"
    code = main(["train", "--data", str(room), "--preset", "ppo-nerf", "--max-steps", "1", "--device", "cpu",
                 "--log2-hashmap-size", "12", "--output", str(tmp_path / "run2")])
    assert code == 0 and "--preset ppo-capture is ppo-nerf with what captures need" in capsys.readouterr().err
