"""process-data: poses recovered from make-scene's environment views, the numpy pose helpers, the
sharpest video frames, and a one-line error with nothing written for every bad input."""

import contextlib
import io
import json
import shutil
import sys
from pathlib import Path

import imageio.v3 as iio
import numpy as np
import pytest

from ppo_nerf.capture import poses as P
from ppo_nerf.capture.frames import extract_frames, laplacian_variance, sharpest_per_window, windows
from ppo_nerf.cli import main
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.data.images import read_image, write_png
from ppo_nerf.data.scene_generator import CAMERA_RADIUS, make_environment_scene

try:
    import pycolmap  # noqa: F401

    NO_PYCOLMAP = None
except ImportError as e:
    NO_PYCOLMAP = f"pycolmap cannot be imported ({e}); pip install -e '.[colmap]'"
needs_pycolmap = pytest.mark.skipif(NO_PYCOLMAP is not None, reason=str(NO_PYCOLMAP))

VIEWS, RESOLUTION = 36, 192


def run_cli(*argv) -> tuple[int, str, str]:
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        code = main([str(a) for a in argv])
    return code, out.getvalue(), err.getvalue()


def one_line_error(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1, err
    assert "Traceback" not in err
    return lines[0]


def no_leftovers(folder: Path) -> None:
    """Nothing half-written beside the output: no hidden temporary siblings."""
    assert not [p.name for p in folder.iterdir() if p.name.startswith(".")]


def blur(img: np.ndarray, k: int) -> np.ndarray:
    """k x k box blur (edge-padded) of a uint8 image."""
    pad = np.pad(img.astype(np.float64), ((k // 2, k // 2), (k // 2, k // 2), (0, 0)), mode="edge")
    h, w = img.shape[:2]
    acc = sum(pad[i:i + h, j:j + w] for i in range(k) for j in range(k))
    return np.round(acc / (k * k)).astype(np.uint8)


def write_video(path: Path, frames: list[np.ndarray], fps: int = 10) -> None:
    iio.imwrite(path, np.stack(frames), plugin="FFMPEG", fps=fps, codec="libx264", quality=9, macro_block_size=1)


@pytest.fixture(scope="module")
def env_scene(tmp_path_factory) -> Path:
    """make-scene --environment: 36 views at 192 px on a spiral, with their known poses."""
    return make_environment_scene(tmp_path_factory.mktemp("env"), n_views=VIEWS, resolution=RESOLUTION, seed=0)


@pytest.fixture(scope="module")
def processed(env_scene, tmp_path_factory):
    """process-data on the environment views (exhaustive matching): (output folder, stdout)."""
    out = tmp_path_factory.mktemp("processed") / "dataset"
    code, stdout, err = run_cli("process-data", "--images", env_scene / "images", "--output", out)
    assert code == 0, err
    return out, stdout


def ground_truth(scene: Path) -> dict[str, np.ndarray]:
    meta = json.loads((scene / "transforms.json").read_text())
    return {Path(f["file_path"]).name: np.array(f["transform_matrix"]) for f in meta["frames"]}


def pose_errors(out: Path, truth: dict[str, np.ndarray]) -> tuple[np.ndarray, np.ndarray, int]:
    """Rotation errors (degrees) and camera-position errors (world units) after the Umeyama similarity
    that best maps the recovered camera centres onto the true ones; and how many were registered."""
    meta = json.loads((out / "transforms.json").read_text())
    names = [Path(f["file_path"]).name for f in meta["frames"]]
    got = np.array([f["transform_matrix"] for f in meta["frames"]])
    want = np.stack([truth[n] for n in names])
    s, r, t = P.umeyama(got[:, :3, 3], want[:, :3, 3])
    pos = s * got[:, :3, 3] @ r.T + t
    rot = P.rotation_error_deg(r @ got[:, :3, :3], want[:, :3, :3])
    return rot, np.linalg.norm(pos - want[:, :3, 3], axis=1), len(names)


# ----------------------------------------------------------------------------- poses.py (numpy only)


def random_rotation(rng) -> np.ndarray:
    q, _ = np.linalg.qr(rng.normal(size=(3, 3)))
    return q * np.sign(np.linalg.det(q))


def test_umeyama_recovers_a_similarity():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(20, 3))
    r, s, t = random_rotation(rng), 2.7, np.array([1.0, -2.0, 0.5])
    dst = s * src @ r.T + t
    s2, r2, t2 = P.umeyama(src, dst)
    assert s2 == pytest.approx(s) and np.allclose(r2, r) and np.allclose(t2, t)
    assert P.umeyama(src, dst, with_scale=False)[0] == 1.0
    # a mirrored point set gets the best proper rotation, never a reflection
    _, r3, _ = P.umeyama(src, src * np.array([1.0, 1.0, -1.0]))
    assert np.linalg.det(r3) == pytest.approx(1.0)
    # noise: the fit is close, not exact
    s4, r4, _ = P.umeyama(src, dst + rng.normal(scale=1e-3, size=dst.shape))
    assert s4 == pytest.approx(s, rel=1e-3) and P.rotation_error_deg(r4, r) < 0.1


def test_rotation_error_and_rotation_to_z():
    rng = np.random.default_rng(1)
    r = random_rotation(rng)
    c, s = np.cos(np.radians(30)), np.sin(np.radians(30))
    about_z = np.array([[c, -s, 0], [s, c, 0], [0, 0, 1]])
    assert P.rotation_error_deg(r, r @ about_z) == pytest.approx(30.0)
    for up in (rng.normal(size=3), np.array([0, 0, 1.0]), np.array([0, 0, -1.0]), np.array([1.0, 0, 0])):
        m = P.rotation_to_z(up)
        assert np.allclose(m @ (up / np.linalg.norm(up)), [0, 0, 1]) and np.allclose(m @ m.T, np.eye(3))
        assert np.linalg.det(m) == pytest.approx(1.0)


def orbit(n: int, centre, radius: float, rng) -> np.ndarray:
    """OpenGL camera-to-world matrices on a sphere around ``centre``, looking at it."""
    from ppo_nerf.data.cameras import look_at

    mats = []
    for _ in range(n):
        d = rng.normal(size=3)
        d[2] = abs(d[2]) + 0.3
        eye = np.asarray(centre) + radius * d / np.linalg.norm(d)
        mats.append(look_at(eye.tolist(), list(centre)).double().numpy())
    return np.stack(mats)


def test_look_at_point_and_its_fallback():
    rng = np.random.default_rng(2)
    c2w = orbit(12, [0.3, -1.0, 2.0], 5.0, rng)
    assert np.allclose(P.look_at_point(c2w), [0.3, -1.0, 2.0], atol=1e-5)
    # forward-facing: every axis parallel -> the centroid of the cameras
    flat = np.repeat(np.eye(4)[None], 5, axis=0)
    flat[:, 0, 3] = np.arange(5.0)
    assert np.allclose(P.look_at_point(flat), [2.0, 0, 0])


def test_opencv_to_opengl_flips_y_and_z():
    rng = np.random.default_rng(3)
    m = np.eye(4)
    m[:3, :3], m[:3, 3] = random_rotation(rng), [1, 2, 3]
    g = P.opencv_to_opengl(m)
    assert np.allclose(g[:3, 0], m[:3, 0]) and np.allclose(g[:3, 1:3], -m[:3, 1:3]) and np.allclose(g[:3, 3], m[:3, 3])
    assert np.allclose(P.opencv_to_opengl(g), m)
    assert np.allclose(P.world_to_camera_to_c2w(np.linalg.inv(m)), m)


def test_normalize_poses_centres_orients_and_scales():
    """True OpenGL poses, moved into an arbitrary COLMAP-like world and converted to OpenCV world-to-camera,
    come back centred on the look-at point, +z up, at mean distance 4, and equal to the truth up to a rotation."""
    rng = np.random.default_rng(4)
    truth = orbit(20, [0.0, 0.0, 0.0], 4.0, rng)
    r, s, t = random_rotation(rng), 0.37, np.array([5.0, -3.0, 1.0])
    sim = np.eye(4)
    sim[:3, :3], sim[:3, 3] = r, t
    colmap_c2w = sim @ truth
    colmap_c2w[:, :3, 3] = s * (truth[:, :3, 3] @ r.T) + t
    w2c = np.linalg.inv(P.opencv_to_opengl(colmap_c2w))
    got, norm = P.normalize_poses(w2c)
    assert np.allclose(np.linalg.norm(got[:, :3, 3], axis=1).mean(), P.CAMERA_RADIUS)
    assert np.allclose(P.look_at_point(got), 0.0, atol=1e-6)
    up = got[:, :3, 1].mean(axis=0)
    assert np.allclose(up / np.linalg.norm(up), [0, 0, 1])
    s2, r2, t2 = P.umeyama(got[:, :3, 3], truth[:, :3, 3])
    assert s2 == pytest.approx(1.0) and np.allclose(t2, 0, atol=1e-6)
    assert P.rotation_error_deg(r2 @ got[:, :3, :3], truth[:, :3, :3]).max() < 1e-4
    # the recorded similarity maps COLMAP's camera centres onto the written ones
    h = np.c_[colmap_c2w[:, :3, 3], np.ones(20)] @ norm.matrix().T
    assert np.allclose(h[:, :3], got[:, :3, 3])
    assert norm.aabb_scale == 4


def test_choose_aabb_scale_is_a_power_of_two_from_the_cameras():
    ring = lambda r: np.array([[r, 0, 0], [0, -r, 0.5]])  # noqa: E731
    assert P.choose_aabb_scale(ring(4.0)) == 4  # the box [-6, 6]^3 holds the orbit and a quarter more
    assert P.choose_aabb_scale(ring(4.7)) == 4
    assert P.choose_aabb_scale(ring(5.0)) == 8
    assert P.choose_aabb_scale(np.array([[0.5, 0, 0]])) == 1
    assert P.choose_aabb_scale(np.array([[1e6, 0, 0]])) == P.MAX_AABB_SCALE


# ----------------------------------------------------------------------------- frames.py


def test_sharpness_ranks_blur_and_picks_the_sharpest_in_each_window():
    rng = np.random.default_rng(5)
    base = (rng.random((64, 80, 3)) * 255).astype(np.uint8)
    scores = [laplacian_variance(blur(base, k)) for k in (1, 3, 5, 7)]
    assert scores == sorted(scores, reverse=True) and scores[0] > 4 * scores[1]
    assert laplacian_variance(np.full((10, 10, 3), 128, np.uint8)) == 0.0
    # windows: even, contiguous, covering every frame; fewer frames than windows -> one frame each
    assert windows(10, 3) == [(0, 3), (3, 6), (6, 10)]
    assert windows(2, 5) == [(0, 1), (1, 2)]
    frames = [blur(base, 1 if i in (1, 5, 6) else 5) for i in range(9)]
    assert sharpest_per_window([laplacian_variance(f) for f in frames], 3) == [1, 5, 6]


def test_video_frames_the_sharpest_of_each_window(tmp_path):
    """A video whose windows each hold one sharp frame among blurred ones: N frames come out, the sharp ones."""
    rng = np.random.default_rng(6)
    sharp_at, frames = [], []
    for w in range(6):
        scene = blur((rng.random((96, 128, 3)) * 255).astype(np.uint8), 2)  # a new view per window
        k = int(rng.integers(0, 4))
        sharp_at.append(4 * w + k)
        frames += [scene if i == k else blur(scene, 7) for i in range(4)]
    video = tmp_path / "walk.mp4"
    write_video(video, frames)
    names = extract_frames(video, 6, 64, tmp_path / "frames")
    assert names == [f"frame_{i:05d}.png" for i in sharp_at]
    img = iio.imread(tmp_path / "frames" / names[0])
    assert img.shape == (48, 64, 3)  # fitted to --max-size 64
    assert sorted(p.name for p in (tmp_path / "frames").iterdir()) == sorted(names)


# ----------------------------------------------------------------------------- the pipeline (pycolmap)


@needs_pycolmap
def test_pose_recovery_from_environment_views(env_scene, processed):
    out, stdout = processed
    rot, pos, registered = pose_errors(out, ground_truth(env_scene))
    assert registered >= 0.9 * VIEWS
    assert rot.max() < 1.0, f"rotation errors up to {rot.max():.3f} degrees"
    assert pos.max() < 0.01 * CAMERA_RADIUS, f"position errors up to {pos.max():.4f} (radius {CAMERA_RADIUS})"
    summary = stdout.strip().splitlines()[-1]
    assert f"registered {registered} of {VIEWS} images" in summary and "mean reprojection error" in summary
    assert " s (" in summary and "transforms.json" in summary
    record = json.loads((out / "process_data.json").read_text())
    assert record["registered"] == registered and record["n_images"] == VIEWS and record["seconds"]["total"] > 0
    assert record["mean_reprojection_error_px"] < 1.0 and record["pycolmap"]


@needs_pycolmap
def test_written_dataset_loads_and_trains(processed, small_config, tmp_path):
    from ppo_nerf.engine.trainer import train

    out, _ = processed
    meta = json.loads((out / "transforms.json").read_text())
    assert meta["camera_model"] == "OPENCV" and meta["w"] == meta["h"] == RESOLUTION
    assert meta["aabb_scale"] == 4 and meta["process_data"]["unregistered"] == []
    assert abs(meta["fl_x"] / (0.5 * RESOLUTION / np.tan(np.pi / 6)) - 1) < 0.01  # the true 60-degree focal length
    written = sorted(Path(f["file_path"]).name for f in meta["frames"])
    assert sorted(p.name for p in (out / "images").iterdir()) == written
    assert not (out / "colmap" / "database.db").exists() and (out / "colmap" / "sparse" / "0" / "cameras.bin").is_file()
    ds = load_dataset(out, "train")
    assert ds.images.shape[1:] == (RESOLUTION, RESOLUTION, 4) and bool((ds.images[..., 3] == 1).all())
    assert ds.cameras.distortion is not None and ds.aabb.tolist() == [[-6.0] * 3, [6.0] * 3]
    assert len(load_dataset(out, "test")) == len(range(0, len(meta["frames"]), 8))
    # 48 px, so that the validation render is quick
    summary = train(small_config("ngp-occ", out, 3, downscale=4), tmp_path / "run", quiet=True)
    assert summary["steps"] == 3 and summary["stopped_by"] == "max_steps" and np.isfinite(summary["final_val_psnr"])


@needs_pycolmap
def test_video_to_dataset(env_scene, tmp_path):
    """The environment views as a video, each shown for three frames of which two are blurred: process-data
    --video keeps the sharp one of each and registers them (sequential matching)."""
    frames, sharp = [], []
    for i in range(VIEWS):
        view = iio.imread(env_scene / "images" / f"r_{i}.png")
        k = i % 3
        sharp.append(3 * i + k)
        frames += [view if j == k else blur(view, 5) for j in range(3)]
    video = tmp_path / "capture.mp4"
    write_video(video, frames)
    out = tmp_path / "dataset"
    code, stdout, err = run_cli("process-data", "--video", video, "--frames", VIEWS, "--matcher", "sequential",
                                "--output", out)
    assert code == 0, err
    meta = json.loads((out / "transforms.json").read_text())
    names = [Path(f["file_path"]).name for f in meta["frames"]]
    assert len(names) >= 0.9 * VIEWS and set(names) <= {f"frame_{i:05d}.png" for i in sharp}
    truth = {f"frame_{s:05d}.png": m for s, m in zip(sharp, ground_truth(env_scene).values())}
    rot, pos, _ = pose_errors(out, truth)
    assert rot.max() < 1.0 and pos.max() < 0.01 * CAMERA_RADIUS
    assert f"of {VIEWS} images" in stdout.strip().splitlines()[-1]


# ----------------------------------------------------------------------------- bad inputs


def test_no_images(tmp_path):
    (tmp_path / "photos").mkdir()
    (tmp_path / "photos" / "notes.txt").write_text("not a photo")
    code, _, err = run_cli("process-data", "--images", tmp_path / "photos", "--output", tmp_path / "out")
    line = one_line_error(err)
    assert code == 2 and "photos" in line and "no images" in line
    assert not (tmp_path / "out").exists()
    code, _, err = run_cli("process-data", "--images", tmp_path / "nowhere", "--output", tmp_path / "out")
    assert code == 2 and "nowhere" in one_line_error(err) and not (tmp_path / "out").exists()
    no_leftovers(tmp_path)


def test_unreadable_video(tmp_path):
    video = tmp_path / "broken.mp4"
    video.write_bytes(b"\x00\x00\x00\x18ftypmp42 this is not a video" * 50)
    code, _, err = run_cli("process-data", "--video", video, "--output", tmp_path / "out")
    line = one_line_error(err)
    assert code == 2 and "broken.mp4" in line and "cannot read the video" in line
    assert not (tmp_path / "out").exists()
    code, _, err = run_cli("process-data", "--video", tmp_path / "missing.mp4", "--output", tmp_path / "out")
    assert code == 2 and "missing.mp4" in one_line_error(err) and not (tmp_path / "out").exists()
    no_leftovers(tmp_path)


def small_photos(folder: Path, n: int = 3) -> Path:
    """``n`` small noise photos of one size: inputs that pass every check made before pycolmap runs."""
    folder.mkdir()
    rng = np.random.default_rng(7)
    for i in range(n):
        write_png(folder / f"p_{i}.png", rng.integers(0, 256, (24, 32, 3), dtype=np.uint8))
    return folder


def test_unreadable_photo(tmp_path):
    photos = small_photos(tmp_path / "photos")
    (photos / "p_1.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    code, _, err = run_cli("process-data", "--images", photos, "--output", tmp_path / "out")
    line = one_line_error(err)
    assert code == 2 and "p_1.png" in line and "not a readable image" in line and not (tmp_path / "out").exists()
    no_leftovers(tmp_path)


def test_pycolmap_missing(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "pycolmap", None)  # `import pycolmap` raises ImportError
    photos = small_photos(tmp_path / "photos")
    code, _, err = run_cli("process-data", "--images", photos, "--output", tmp_path / "out")
    line = one_line_error(err)
    assert code == 2 and "pycolmap" in line and "pip install -e '.[colmap]'" in line
    assert not (tmp_path / "out").exists()
    no_leftovers(tmp_path)


@needs_pycolmap
def test_too_few_registered_lists_them_and_leaves_the_output_as_it_was(env_scene, tmp_path):
    """36 views that register and 4 blank photos that cannot (no features): 90 % < --min-registered 0.95."""
    photos = tmp_path / "photos"
    shutil.copytree(env_scene / "images", photos)
    for i in range(4):
        write_png(photos / f"blank_{i}.png", np.full((RESOLUTION, RESOLUTION, 3), 90 + 30 * i, np.uint8))
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("an older dataset")
    code, _, err = run_cli("process-data", "--images", photos, "--min-registered", 0.95, "--overwrite", "--output", out)
    line = one_line_error(err)
    assert code == 2 and "fewer than --min-registered 95 %" in line
    assert all(f"blank_{i}.png" in line for i in range(4)) and "r_0.png" not in line
    assert [p.name for p in out.iterdir()] == ["keep.txt"] and (out / "keep.txt").read_text() == "an older dataset"
    no_leftovers(tmp_path)


def test_output_that_holds_something_needs_overwrite_and_bad_flags(tmp_path):
    photos = small_photos(tmp_path / "photos")
    out = tmp_path / "out"
    out.mkdir()
    (out / "keep.txt").write_text("x")
    code, _, err = run_cli("process-data", "--images", photos, "--output", out)
    assert code == 2 and "--overwrite" in one_line_error(err) and [p.name for p in out.iterdir()] == ["keep.txt"]
    code, _, err = run_cli("process-data", "--images", photos, "--overwrite", "--output", photos)
    assert code == 2 and "input" in one_line_error(err) and len(list(photos.iterdir())) == 3
    code, _, err = run_cli("process-data", "--images", photos, "--frames", 10, "--output", tmp_path / "new")
    assert code == 2 and "--frames" in one_line_error(err)
    code, _, err = run_cli("process-data", "--images", photos, "--min-registered", 1.5, "--output", tmp_path / "new")
    assert code == 2 and "--min-registered" in one_line_error(err) and not (tmp_path / "new").exists()
    no_leftovers(tmp_path)


@needs_pycolmap
def test_sparse_depth_maps_agree_with_the_true_depth(env_scene, processed):
    """process-data's depth/NAME.png (COLMAP's points, capture/sparse_depth.py) against make-scene's
    true depth at the same pixels, once the similarity between the two worlds is taken out."""
    out, _ = processed
    meta = json.loads((out / "transforms.json").read_text())
    truth_meta = json.loads((env_scene / "transforms.json").read_text())
    truth = {Path(f["file_path"]).name: f for f in truth_meta["frames"]}
    got = np.array([f["transform_matrix"] for f in meta["frames"]])
    want = np.stack([np.array(truth[Path(f["file_path"]).name]["transform_matrix"]) for f in meta["frames"]])
    s, _, _ = P.umeyama(got[:, :3, 3], want[:, :3, 3])
    ds = load_dataset(out, "all", depth=True)
    errors, known = [], 0
    for i, f in enumerate(meta["frames"]):
        x, y, sparse = ds.depths[i].numpy().T  # each point's position (pixels) and distance
        true = read_image(env_scene / truth[Path(f["file_path"]).name]["depth_file_path"])[..., 0] * 65535.0
        true = true[y.astype(int), x.astype(int)] / truth_meta["depth_scale"]  # the pixel holding the point
        known += len(sparse)
        errors.append(np.abs(s * sparse / true - 1.0))
    errors = np.concatenate(errors)
    assert known > 50 * len(meta["frames"]), known  # hundreds of points per view of the textured room
    assert np.median(errors) < 0.01 and np.mean(errors < 0.05) > 0.9, (np.median(errors), np.mean(errors < 0.05))


def test_large_sets_trade_features_for_time(tmp_path):
    """Settings left at None follow the photo count (and size): COLMAP's up to LARGE_SET images, fewer
    features, no guided pass and, for detailed photos, no doubled image above; given ones are kept."""
    from ppo_nerf.capture.process import LARGE_SET, LARGE_SET_FEATURES, ProcessConfig, resolve_sfm_settings

    cfg = ProcessConfig(output=tmp_path / "out", images=tmp_path)
    pick = lambda c: (c.max_features, c.first_octave, c.guided_matching)  # noqa: E731
    assert pick(resolve_sfm_settings(cfg, 13, 2736)) == (8192, -1, True)
    assert pick(resolve_sfm_settings(cfg, LARGE_SET + 1, 3024)) == (LARGE_SET_FEATURES, 0, False)
    assert pick(resolve_sfm_settings(cfg, LARGE_SET + 1, 192)) == (LARGE_SET_FEATURES, -1, False)
    given = ProcessConfig(output=tmp_path / "out", images=tmp_path, max_features=8192, first_octave=-1,
                          guided_matching=True)
    assert pick(resolve_sfm_settings(given, 50, 3024)) == (8192, -1, True)
    video = ProcessConfig(output=tmp_path / "out", video=tmp_path / "v.mp4", matcher="sequential", guided_matching=True)
    assert resolve_sfm_settings(video, 10, 640).guided_matching is False
    from ppo_nerf.cli import make_parser

    args = make_parser().parse_args(["process-data", "--images", "x", "--output", "y"])
    assert (args.max_features, args.first_octave, args.guided_matching) == (None, None, None)
    args = make_parser().parse_args(["process-data", "--images", "x", "--output", "y", "--no-guided-matching",
                                     "--first-octave", "0", "--max-features", "4096"])
    assert (args.max_features, args.first_octave, args.guided_matching) == (4096, 0, False)
