"""Frames of different sizes and intrinsics (a phone held two ways): per-frame intrinsics through the
loader, the pixel sampler, training, eval and export; process-data on views in two orientations, its
copies at --max-size, and a failure that says what to try."""

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from ppo_nerf.capture.diagnosis import FEW_FEATURES, diagnose
from ppo_nerf.capture.photos import check_photos, write_feature_inputs
from ppo_nerf.data.cameras import generate_rays
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import read_image, write_png
from ppo_nerf.data.scene_generator import make_environment_scene
from ppo_nerf.engine.pixels import PixelSampler, locate
from test_process_data import (CAMERA_RADIUS, ground_truth, needs_pycolmap, no_leftovers, one_line_error, pose_errors,
                               run_cli, write_video)


def two_orientations(scene: Path, out: Path) -> Path:
    """The instant-ngp ``scene``'s square views centre-cropped to 4:3, even frames landscape and odd ones
    portrait: the same pinhole camera (one focal length, the principal point at each crop's centre) held
    two ways. Writes ``out/images`` and ``out/transforms.json`` with each frame's own intrinsics."""
    meta = json.loads((scene / "transforms.json").read_text())
    (out / "images").mkdir(parents=True)
    frames = []
    for i, fr in enumerate(meta["frames"]):
        img = read_image(scene / fr["file_path"])
        n = img.shape[0]
        k = n // 8  # crop 1/8 off each side of the short one: 4:3
        img = img[k:n - k] if i % 2 == 0 else img[:, k:n - k]
        h, w = img.shape[:2]
        write_png(out / fr["file_path"], np.round(img[..., :3] * 255).astype(np.uint8))
        frames.append({**fr, "fl_x": meta["fl_x"], "fl_y": meta["fl_y"], "cx": w / 2, "cy": h / 2, "w": w, "h": h})
    shared = {k: v for k, v in meta.items() if k not in ("frames", "fl_x", "fl_y", "cx", "cy", "w", "h")}
    (out / "transforms.json").write_text(json.dumps({**shared, "frames": frames}))
    return out


@pytest.fixture(scope="module")
def small_mixed(tmp_path_factory) -> Path:
    """16 room views at 32 px, cropped to 32x24 and 24x32 in turn (no pycolmap: the true poses)."""
    root = tmp_path_factory.mktemp("mixed")
    scene = make_environment_scene(root / "square", n_views=16, resolution=32, seed=1)
    return two_orientations(scene, root / "mixed")


# ----------------------------------------------------------------------------- loader, pixels


def test_per_frame_intrinsics_load_as_each_frames_own(small_mixed):
    ds = load_dataset(small_mixed, "all")
    cams = ds.cameras
    assert isinstance(ds.images, list) and not cams.uniform and len(ds) == 16
    assert [tuple(im.shape[:2]) for im in ds.images] == [(24, 32) if i % 2 == 0 else (32, 24) for i in range(16)]
    assert cams.widths.tolist() == [32, 24] * 8 and cams.heights.tolist() == [24, 32] * 8
    assert cams.cx.tolist() == [16.0, 12.0] * 8 and cams.cy.tolist() == [12.0, 16.0] * 8
    assert (cams.width, cams.height) == (32, 24)
    sub = cams[[1, 2]]
    assert sub.widths.tolist() == [24, 32] and (sub.width, sub.height) == (24, 32)
    half = load_dataset(small_mixed, "all", downscale=2).cameras  # each frame's own size, halved
    assert half.widths.tolist() == [16, 12] * 8 and float(half.cx[1]) == 6.0
    # a frame's w/h that differ from its file: that frame's intrinsics are scaled to the file
    meta = json.loads((small_mixed / "transforms.json").read_text())
    meta["frames"][1].update(w=48, h=64, cx=24.0, cy=32.0, fl_x=2 * meta["frames"][1]["fl_x"])
    other = small_mixed.parent / "rescaled"
    shutil.copytree(small_mixed, other)
    (other / "transforms.json").write_text(json.dumps(meta))
    c2 = load_dataset(other, "all").cameras
    assert float(c2.cx[1]) == 12.0 and float(c2.fx[1]) == pytest.approx(float(cams.fx[1]))


def test_pixel_sampler_finds_each_pixels_frame_and_place(small_mixed):
    """The flat index's binary search against a plain loop over the frames; on one size, against the
    division the sampler used before."""
    ds = load_dataset(small_mixed, "all")
    sampler = PixelSampler(ds, torch.device("cpu"))
    assert len(sampler) == sum(im.shape[0] * im.shape[1] for im in ds.images)
    idx = torch.randint(0, len(sampler), (4000,), generator=torch.Generator().manual_seed(0))
    img, px, py = locate(idx, sampler.starts, sampler.widths)
    table = [(i, x, y) for i, im in enumerate(ds.images) for y in range(im.shape[0]) for x in range(im.shape[1])]
    assert list(zip(img.tolist(), px.tolist(), py.tolist())) == [table[i] for i in idx.tolist()]
    assert all(torch.equal(sampler.rgba[j], ds.images[i][y, x]) for j, (i, x, y) in
               zip(idx[:200].tolist(), table_take(table, idx[:200])))
    # one size: the same as idx // (h * w), idx % w
    starts, widths = torch.arange(5) * 12, torch.full((5,), 4)
    flat = torch.arange(60)
    i2, x2, y2 = locate(flat, starts, widths)
    assert torch.equal(i2, flat // 12) and torch.equal(x2, flat % 12 % 4) and torch.equal(y2, flat % 12 // 4)


def table_take(table, idx):
    return [table[i] for i in idx.tolist()]


def test_rays_of_a_portrait_frame_go_through_its_own_centre(small_mixed):
    cams = load_dataset(small_mixed, "all").cameras
    # the centre pixel of a portrait frame (24x32) and of a landscape one (32x24) look straight ahead
    for i, (x, y) in ((0, (15.5, 11.5)), (1, (11.5, 15.5))):
        o, d = generate_rays(cams, torch.tensor([i]), torch.tensor([x]), torch.tensor([y]))
        ahead = -cams.c2w[i, :3, 2]
        assert torch.allclose(d[0], ahead, atol=1e-6)


def test_train_eval_export_on_two_orientations(small_mixed, small_config, tmp_path):
    from ppo_nerf.engine.trainer import train
    from ppo_nerf.eval.evaluate import evaluate
    from ppo_nerf.eval.render import render
    from ppo_nerf.web.export import export_run

    run = tmp_path / "run"
    summary = train(small_config("ngp-occ", small_mixed, 4), run, quiet=True)
    assert summary["steps"] == 4 and np.isfinite(summary["final_val_psnr"])
    scene = json.loads((run / "scene.json").read_text())
    assert (scene["width"], scene["height"]) == (24, 32)  # the first training frame (frame 1: every 8th is test)
    report = evaluate(run, tmp_path / "eval.json", quiet=True)
    sizes = [(r["width"], r["height"]) for r in report["per_image"]]
    assert sizes == [(32, 24), (32, 24)] and report["results"]["width"] == 32  # test frames 0 and 8: landscape
    assert read_image(tmp_path / "eval_images" / "r_0.png").shape[:2] == (24, 32)
    render(run, tmp_path / "view.png", quiet=True)
    assert read_image(tmp_path / "view.png").shape[:2] == (32, 24)
    export_run(run, tmp_path / "bundle")
    camera = json.loads((tmp_path / "bundle" / "manifest.json").read_text())["camera"]
    assert (camera["width"], camera["height"]) == (24, 32)
    assert camera["fov_x"] == pytest.approx(2 * np.arctan(12 / scene["focal"]))


# ----------------------------------------------------------------------------- photos, diagnosis (no pycolmap)


def test_photos_of_any_size_and_orientation(tmp_path):
    from PIL import Image

    photos = tmp_path / "photos"
    photos.mkdir()
    write_png(photos / "a.png", np.zeros((48, 64, 3), np.uint8))
    write_png(photos / "b.png", np.zeros((64, 48, 3), np.uint8))
    exif = Image.Exif()
    exif[274] = 6  # stored landscape, shown turned a quarter: portrait
    Image.fromarray(np.zeros((30, 40, 3), np.uint8)).save(photos / "c.jpg", exif=exif)
    ps = check_photos(photos, 32)
    assert ps.sizes == [(64, 48), (48, 64), (30, 40)] and ps.orientations == [1, 1, 6]
    assert ps.copy_sizes == [(32, 24), (24, 32), (24, 32)]
    inputs = write_feature_inputs(ps, tmp_path / "input", feature_size=36)
    # as they are (links) where COLMAP reads them upright; the turned one written upright, fitted to 36 px
    assert inputs == {"a.png": "64x48/a.png", "b.png": "48x64/b.png", "c.png": "27x36/c.png"}
    assert (tmp_path / "input" / "64x48" / "a.png").is_symlink()
    assert read_image(tmp_path / "input" / "27x36" / "c.png").shape[:2] == (36, 27)


def test_diagnosis_names_the_cause_and_the_fix():
    names = [f"{i}.png" for i in range(6)]
    few = diagnose(names, dict.fromkeys(names, 300), dict.fromkeys(names, 2), False, False, "exhaustive", 3200, 480)
    assert "features too few" in few and "small or blurred" in few and "480 px" in few
    big = diagnose(names, dict.fromkeys(names, 300), {}, False, False, "exhaustive", 1000, 2736)
    assert "larger --feature-size" in big
    lone = diagnose(names, dict.fromkeys(names, 5000), {}, True, False, "exhaustive", 3200, 3200)
    assert "match no other" in lone and "overlap too little" in lone and "closer together" in lone
    start = diagnose(names, dict.fromkeys(names, 5000), dict.fromkeys(names, 3), False, False, "exhaustive", 3200, 3200)
    assert start.startswith("no initial pair") and "take more" in start
    video = diagnose(names, dict.fromkeys(names, 5000), {}, False, True, "exhaustive", 3200, 3200)
    assert "--matcher sequential" in video
    assert "--matcher exhaustive" in diagnose(names, dict.fromkeys(names, 5000), {}, False, False, "sequential",
                                              3200, 3200)
    assert FEW_FEATURES > 850  # buddha at 480 px: 600 to 850 per photo, none registered


# ----------------------------------------------------------------------------- process-data (pycolmap)


@pytest.fixture(scope="module")
def env_two_ways(tmp_path_factory) -> tuple[Path, Path]:
    """36 room views at 192 px cropped to 192x144 and 144x192 in turn: (scene with the true poses, photos)."""
    root = tmp_path_factory.mktemp("env2")
    square = make_environment_scene(root / "square", n_views=36, resolution=192, seed=0)
    scene = two_orientations(square, root / "two_ways")
    return scene, scene / "images"


@needs_pycolmap
def test_pose_recovery_from_views_in_two_orientations(env_two_ways, tmp_path):
    from ppo_nerf.capture.process import ProcessConfig, process_data

    scene, photos = env_two_ways
    full, small = tmp_path / "full", tmp_path / "small"
    # one thread: COLMAP's multithreaded steps are not repeatable to the bit, and the two runs are compared
    result = process_data(ProcessConfig(output=full, images=photos, num_threads=1))
    rot, pos, registered = pose_errors(full, ground_truth(scene))
    assert registered >= 0.9 * 36 and rot.max() < 1.0 and pos.max() < 0.01 * CAMERA_RADIUS, (rot.max(), pos.max())
    meta = json.loads((full / "transforms.json").read_text())
    assert "fl_x" not in meta and json.loads((full / "process_data.json").read_text())["cameras"] == 2
    true_f = json.loads((scene / "transforms.json").read_text())["frames"][0]["fl_x"]
    for fr in meta["frames"]:
        landscape = int(Path(fr["file_path"]).stem[2:]) % 2 == 0
        assert (fr["w"], fr["h"]) == ((192, 144) if landscape else (144, 192))
        assert abs(fr["fl_x"] / true_f - 1) < 0.02 and abs(fr["cx"] - fr["w"] / 2) < 1e-6
    assert "192x144, 144x192" in result.summary()
    # --max-size: copies at 96 px, the same poses (found on the same full-size views), intrinsics halved
    process_data(ProcessConfig(output=small, images=photos, max_size=96, num_threads=1))
    meta_small = json.loads((small / "transforms.json").read_text())
    assert [f["file_path"] for f in meta_small["frames"]] == [f["file_path"] for f in meta["frames"]]
    for a, b in zip(meta["frames"], meta_small["frames"]):
        assert np.allclose(a["transform_matrix"], b["transform_matrix"], atol=1e-6)
        assert (b["w"], b["h"]) == (a["w"] // 2, a["h"] // 2) and b["fl_x"] == pytest.approx(a["fl_x"] / 2)
        assert b["cx"] == pytest.approx(a["cx"] / 2) and b["k1"] == a["k1"]
        assert read_image(small / b["file_path"]).shape[:2] == (b["h"], b["w"])
    ds = load_dataset(small, "train")
    assert sorted({tuple(im.shape[:2]) for im in ds.images}) == [(72, 96), (96, 72)]


@needs_pycolmap
def test_failure_from_features_too_few(env_scene_small, tmp_path):
    """Views shrunk to 40 px: SIFT finds a few features each, nothing registers."""
    photos = tmp_path / "photos"
    photos.mkdir()
    for p in sorted((env_scene_small / "images").iterdir())[:12]:
        img = read_image(p)[::4, ::4, :3]
        write_png(photos / p.name, np.round(img * 255).astype(np.uint8))
    out = tmp_path / "out"
    code, _, err = run_cli("process-data", "--images", photos, "--output", out)
    line = one_line_error(err)
    assert code == 2 and "features too few" in line and "small or blurred" in line, line
    assert not out.exists()
    no_leftovers(tmp_path)


@pytest.fixture(scope="module")
def env_scene_small(tmp_path_factory) -> Path:
    return make_environment_scene(tmp_path_factory.mktemp("env160"), n_views=12, resolution=160, seed=2)


def noise(n: int, size: int, seed: int) -> list[np.ndarray]:
    """``n`` unrelated images of blotchy noise: features aplenty, no two of them overlap."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        coarse = rng.integers(0, 256, (size // 8, size // 8, 3), dtype=np.uint8)
        out.append(np.kron(coarse, np.ones((8, 8, 1), np.uint8)))
    return out


@needs_pycolmap
def test_failure_from_too_little_overlap(tmp_path):
    photos = tmp_path / "photos"
    photos.mkdir()
    for i, img in enumerate(noise(8, 512, 0)):
        write_png(photos / f"p_{i}.png", img)
    out = tmp_path / "out"
    code, _, err = run_cli("process-data", "--images", photos, "--output", out)
    line = one_line_error(err)
    assert code == 2 and "overlap too little" in line and "closer together" in line, line
    assert "p_0.png" in line and not out.exists()
    no_leftovers(tmp_path)


@needs_pycolmap
def test_failure_of_a_video_suggests_the_sequential_matcher(tmp_path):
    video = tmp_path / "unrelated.mp4"
    write_video(video, noise(8, 256, 1))
    out = tmp_path / "out"
    code, _, err = run_cli("process-data", "--video", video, "--output", out)
    line = one_line_error(err)
    assert code == 2 and "--matcher sequential" in line and not out.exists(), line
    no_leftovers(tmp_path)
