"""``ppo-nerf process-data``: photos or a video -> COLMAP poses -> an instant-ngp dataset folder.

The pipeline, top to bottom: check the inputs (headers only) and the output folder, check that
pycolmap imports, then inside a temporary sibling of the output (:mod:`.staging`): what COLMAP
reads (the photos themselves, or upright copies, one folder per size, :mod:`.photos`; or the
sharpest video frames, :mod:`.frames`), structure from motion on them at their own resolution
(:mod:`.colmap`), the share of images registered (else the cause and what to try,
:mod:`.diagnosis`), the poses in the project's world (:mod:`.poses`), the copies at ``--max-size``
and ``transforms.json`` with the intrinsics scaled to the copies; the sibling becomes the output
folder only at the end.

The output folder (docs/captures.md):
- ``transforms.json``: instant-ngp / nerfstudio keys that :mod:`ppo_nerf.data.instant_ngp` reads:
  ``camera_model`` OPENCV, ``aabb_scale`` and ``frames`` (``file_path`` ``images/NAME.png``,
  ``transform_matrix`` camera-to-world, OpenGL, and each frame's own ``fl_x fl_y cx cy w h k1 k2
  p1 p2``), in natural name order; the same intrinsics also at the top level where every frame
  has one camera; besides, ``colmap_to_world`` (the 4x4 similarity from COLMAP's world) and
  ``process_data`` (what was registered, the error, the matcher, pycolmap's version);
- ``images/``: the registered images as 8-bit RGB PNG, each its photo fitted to ``--max-size``;
- ``colmap/sparse/0/``: COLMAP's model (``cameras.bin``, ``images.bin``, ``points3D.bin``);
- ``depth/``: each image's sparse depth map from COLMAP's points (capture/sparse_depth.py), named by
  its frame's ``depth_file_path``, for the depth loss of the capture preset;
- ``process_data.json``: the counts, the mean reprojection error, the time of each step, the settings
  and the pycolmap version.
"""

from __future__ import annotations

import dataclasses

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ppo_nerf.capture.colmap import FEATURE_SIZE, MATCHERS, MAX_FEATURES, SfMResult, reconstruct, require_pycolmap
from ppo_nerf.capture.diagnosis import diagnose
from ppo_nerf.capture.frames import extract_frames, probe_video
from ppo_nerf.capture.photos import (PhotoSet, check_photos, copy_name, fit_size, load_rgb, resize_rgb, write_copies,
                                     write_feature_inputs)
from ppo_nerf.data.images import write_png
from ppo_nerf.capture.poses import CAMERA_RADIUS, Normalization, normalize_poses
from ppo_nerf.capture.sparse_depth import write_depth_maps
from ppo_nerf.capture.staging import check_output, staged_folder
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.files import write_json

DEFAULT_FRAMES = 50
_LISTED = 10  # unregistered images named in an error before "and N more"


@dataclass
class ProcessConfig:
    """The settings of one ``process-data`` run (each a flag of the command)."""

    output: Path
    """``--output``: the dataset folder to write (new, empty, or replaced with ``overwrite``)."""
    images: Path | None = None
    """``--images``: a folder of photos (PNG, JPEG, TIFF, BMP, WebP; not its subfolders), of any sizes
    and orientations. Exactly one of ``images`` and ``video``."""
    video: Path | None = None
    """``--video``: a video file that ffmpeg reads (mp4, mov, mkv, ...)."""
    frames: int | None = None
    """``--frames``: with ``video``, how many frames to keep: the sharpest of each of that many even
    windows of the video (None: ``DEFAULT_FRAMES``, 50; all frames where the video has fewer)."""
    max_size: int | None = None
    """``--max-size``: the long side of the copies written for training at most this many pixels (never
    enlarged), each photo on its own. Poses come from the photos at ``feature_size`` whatever this is.
    None: the photos' own size."""
    feature_size: int = FEATURE_SIZE
    """``--feature-size``: the long side at most this many pixels where SIFT looks for features (COLMAP's
    default, 3200; larger photos are downsampled for the features only, the poses stay theirs)."""
    max_features: int | None = None
    """``--max-features``: SIFT features kept per image; fewer makes matching and mapping faster at some
    risk for photos far apart. None: COLMAP's 8192 for up to ``LARGE_SET`` images, ``LARGE_SET_FEATURES``
    above (see ``LARGE_SET``)."""
    first_octave: int | None = None
    """``--first-octave``: where SIFT's scale pyramid starts: -1 doubles each image first (COLMAP's
    default; it finds the fine features that photos seen from far apart share), 0 starts at the image's
    own size, about half the time. None: 0 for more than ``LARGE_SET`` images whose long side SIFT sees
    (at most ``feature_size``) is ``FULL_SIZE_OCTAVE_FROM`` pixels or more, else -1."""
    guided_matching: bool | None = None
    """``--guided-matching`` / ``--no-guided-matching``: exhaustive matching guided by each pair's
    two-view geometry, a second pass that finds the matches the first missed along the epipolar lines.
    On buddha it registers the photos seen from far apart (12 of 13 against 11), at about 33 s more
    matching for 13 photos (0.4 s a pair). None: on for up to ``LARGE_SET`` images, off above. Never
    with ``--matcher sequential``: a video's neighbouring frames overlap enough, and on the blurred
    frames of tests/test_process_data.py it placed the first frame worse."""
    min_pose_inliers: int = 50
    """``--min-pose-inliers``: verified 2D-3D matches an image needs before mapping places it (COLMAP's
    default is 30). A photo seen by its neighbours through fewer is left out and named rather than
    placed a few degrees wrong: on buddha, 00060 (42 matches to its best neighbour) lands 1.8 to 3.4
    degrees off at 30, depending on the seed, and the others follow it in the alignment."""
    camera_per_image: bool = False
    """``--camera-per-image``: one COLMAP camera (intrinsics) per photo; otherwise one per photo size,
    so the same phone held two ways gives two cameras."""
    matcher: str = "exhaustive"
    """``--matcher``: ``exhaustive`` matches every pair (photos in any order; time grows with the square
    of their number), ``sequential`` each image with its neighbours in name order (a video)."""
    min_registered: float = 0.5
    """``--min-registered``: the share of the images (0 to 1] that must get a pose, else an error that
    names the ones that did not."""
    overwrite: bool = False
    """``--overwrite``: replace an ``output`` folder that holds something (at the very end, on success)."""
    seed: int = 0
    """``--seed``: COLMAP's random seed (RANSAC, mapping), for repeatable runs."""
    num_threads: int = -1
    """Threads COLMAP uses (-1: every core)."""
    verbose: bool = False
    """``--verbose``: show COLMAP's own log on stderr (otherwise its errors only)."""


LARGE_SET = 24
"""Above this many images, the SfM settings left at None trade features for time: matching every pair
grows with the square of the count (1,225 pairs for 50 photos against 78 for 13) and mapping with the
features, while more photos of one scene overlap more, so each needs fewer. Measured on 50 views of the
generated room at 3024x3024 (docs/captures.md): COLMAP's settings take over 14 minutes on two cores,
these 3.4 minutes, every view registered within 0.02 degrees."""
LARGE_SET_FEATURES = 2048
"""``max_features`` None above ``LARGE_SET`` images."""
FULL_SIZE_OCTAVE_FROM = 1600
"""Long side (pixels SIFT sees) from which a large set's photos have fine detail to spare (``first_octave``)."""


def resolve_sfm_settings(cfg: ProcessConfig, n_images: int, largest_side: int) -> ProcessConfig:
    """``cfg`` with ``max_features``, ``first_octave`` and ``guided_matching`` decided where they are None,
    for ``n_images`` images whose long side is at most ``largest_side`` (see ``LARGE_SET``)."""
    large = n_images > LARGE_SET
    detailed = large and min(largest_side, cfg.feature_size) >= FULL_SIZE_OCTAVE_FROM
    return dataclasses.replace(
        cfg, max_features=cfg.max_features or (LARGE_SET_FEATURES if large else MAX_FEATURES),
        first_octave=cfg.first_octave if cfg.first_octave is not None else (0 if detailed else -1),
        guided_matching=(cfg.guided_matching if cfg.guided_matching is not None else not large)
        and cfg.matcher == "exhaustive")


@dataclass
class ProcessResult:
    """What a run did: the counts, the fit, the times; :meth:`summary` is the command's closing line."""

    output: Path
    n_images: int
    registered: list[str]  # copies in images/, in the order of transforms.json
    unregistered: list[str]  # the input files (photos) or frames that got no pose
    mean_reprojection_error: float
    sizes: list[tuple[int, int]]  # the distinct sizes of the copies, in frame order
    n_cameras: int
    aabb_scale: int
    seconds: dict[str, float] = field(default_factory=dict)  # images or frames, features, matching, mapping, total
    features: list[int] = field(default_factory=list)  # SIFT features kept per image (what matching's time follows)

    def record(self, cfg: ProcessConfig) -> dict:
        """``process_data.json``: this result, the settings and the versions that made it."""
        import platform

        import pycolmap

        return {"source": str(cfg.images if cfg.images is not None else cfg.video), "matcher": cfg.matcher,
                "frames": cfg.frames, "max_size": cfg.max_size, "feature_size": cfg.feature_size,
                "max_features": cfg.max_features, "first_octave": cfg.first_octave,
                "guided_matching": cfg.guided_matching, "min_pose_inliers": cfg.min_pose_inliers,
                "camera_per_image": cfg.camera_per_image, "seed": cfg.seed,
                "n_images": self.n_images, "registered": len(self.registered), "unregistered": self.unregistered,
                "mean_reprojection_error_px": self.mean_reprojection_error,
                "sizes": [list(s) for s in self.sizes], "cameras": self.n_cameras,
                "aabb_scale": self.aabb_scale, "seconds": self.seconds,
                "features_per_image": _spread(self.features), "pycolmap": pycolmap.__version__,
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}}

    def summary(self) -> str:
        steps = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items() if k != "total")
        line = (f"registered {len(self.registered)} of {self.n_images} images, mean reprojection error "
                f"{self.mean_reprojection_error:.2f} px, {self.seconds['total']:.1f} s ({steps}); "
                f"{', '.join(f'{w}x{h}' for w, h in self.sizes)}, aabb_scale {self.aabb_scale} -> {self.output / 'transforms.json'}")
        if self.unregistered:
            line += f"; not registered: {_listed(self.unregistered)}"
        return line


def _spread(values: list[int]) -> dict[str, float]:
    """min, median and max of a list of counts (empty: {})."""
    if not values:
        return {}
    return {"min": min(values), "median": float(np.median(values)), "max": max(values)}


def check_config(cfg: ProcessConfig) -> None:
    """PPONeRFError for settings that cannot go together or are out of range."""
    if (cfg.images is None) == (cfg.video is None):
        raise PPONeRFError("process-data needs one of --images DIR and --video FILE")
    if cfg.frames is not None and cfg.video is None:
        raise PPONeRFError("--frames picks frames of a --video; with --images every photo is used")
    if cfg.frames is not None and cfg.frames < 2:
        raise PPONeRFError(f"--frames must be at least 2, got {cfg.frames}")
    if cfg.max_size is not None and cfg.max_size < 16:
        raise PPONeRFError(f"--max-size must be at least 16 pixels, got {cfg.max_size}")
    if cfg.feature_size < 16:
        raise PPONeRFError(f"--feature-size must be at least 16 pixels, got {cfg.feature_size}")
    if cfg.min_pose_inliers < 3:
        raise PPONeRFError(f"--min-pose-inliers must be at least 3, got {cfg.min_pose_inliers}")
    if cfg.max_features is not None and cfg.max_features < 16:
        raise PPONeRFError(f"--max-features must be at least 16, got {cfg.max_features}")
    if cfg.matcher not in MATCHERS:
        raise PPONeRFError(f"--matcher must be one of {', '.join(MATCHERS)}, got {cfg.matcher!r}")
    if not 0.0 < cfg.min_registered <= 1.0:
        raise PPONeRFError(f"--min-registered must be a share in (0, 1], got {cfg.min_registered}")


def process_data(cfg: ProcessConfig, log: Callable[[str], None] | None = None) -> ProcessResult:
    """Runs the pipeline of the module docstring; ``log`` gets one line per step."""
    t0 = time.perf_counter()
    say = log or (lambda _: None)
    check_config(cfg)
    output = Path(cfg.output)
    source = Path(cfg.images if cfg.images is not None else cfg.video)
    check_output(output, cfg.overwrite, (source,))
    photos = check_photos(source, cfg.max_size) if cfg.images is not None else None
    largest_side = max(max(s) for s in photos.sizes) if photos is not None else max(probe_video(source))
    require_pycolmap()

    with staged_folder(output, cfg.overwrite) as tmp:
        seconds: dict[str, float] = {}
        inputs, sources = _colmap_inputs(cfg, source, photos, tmp / "colmap" / "input", seconds, say)
        names = list(inputs)
        if len(names) < 2:
            raise PPONeRFError(f"{source}: {len(names)} image; structure from motion needs at least 2")
        cfg = resolve_sfm_settings(cfg, len(names), largest_side)
        sfm = reconstruct(tmp / "colmap" / "input", [inputs[n] for n in names], tmp / "colmap", cfg.matcher,
                          cfg.seed, cfg.num_threads, cfg.verbose, log, cfg.feature_size, cfg.max_features,
                          cfg.camera_per_image, cfg.guided_matching, cfg.min_pose_inliers, cfg.first_octave)
        registered = [n for n in names if inputs[n] in sfm.w2c]
        _check_registered(cfg, source, names, registered, inputs, sources, sfm, largest_side)
        seconds.update(sfm.seconds)
        t = time.perf_counter()
        copy_sizes = _write_training_copies(cfg, photos, registered, inputs, tmp, say)
        seconds["copies"] = time.perf_counter() - t
        c2w, norm = normalize_poses(np.stack([sfm.w2c[inputs[n]] for n in registered]))
        for leftover in ("input", "database.db"):
            _remove(tmp / "colmap" / leftover)
        failed = [sources[n] for n in names if n not in registered]
        intrinsics = [scaled_intrinsics(sfm, inputs[n], copy_sizes[n]) for n in registered]
        scale = write_depth_maps(tmp, registered, [sfm.observations[inputs[n]] for n in registered],
                                 [(sfm.cameras[inputs[n]].width, sfm.cameras[inputs[n]].height) for n in registered],
                                 [copy_sizes[n] for n in registered], c2w[:, :3, 3], norm.matrix())
        write_json(tmp / "transforms.json",
                   transforms_json(sfm, registered, intrinsics, c2w, norm, failed, cfg, depth_scale=scale))
        seconds["total"] = time.perf_counter() - t0
        sizes = [copy_sizes[n] for n in registered]
        result = ProcessResult(output=output, n_images=len(names), registered=registered, unregistered=failed,
                               mean_reprojection_error=sfm.mean_reprojection_error,
                               sizes=sorted(set(sizes), key=sizes.index),
                               n_cameras=len({id(sfm.cameras[inputs[n]]) for n in registered}),
                               aabb_scale=norm.aabb_scale, seconds=seconds,
                               features=[sfm.keypoints.get(inputs[n], 0) for n in names])
        # How these poses were made, beside them: the counts, the fit, the times, the settings.
        write_json(tmp / "process_data.json", result.record(cfg))
    return result


def _colmap_inputs(cfg: ProcessConfig, source: Path, photos: PhotoSet | None, input_dir: Path,
                   seconds: dict, say: Callable[[str], None]) -> tuple[dict[str, str], dict[str, str]]:
    """What COLMAP reads, under ``input_dir``: copy name -> its path there, and copy name -> the input's name."""
    t = time.perf_counter()
    if photos is not None:
        sizes = sorted(set(photos.sizes), key=photos.sizes.index)
        say(f"process-data: {len(photos.paths)} images from {source} ({', '.join(f'{w}x{h}' for w, h in sizes)}), "
            f"copies at {cfg.max_size or 'full'} px")
        inputs = write_feature_inputs(photos, input_dir, cfg.feature_size)
        sources = {n: p.name for n, p in zip(inputs, photos.paths)}
        seconds["images"] = time.perf_counter() - t
    else:
        say(f"process-data: frames of {source}")
        frames = extract_frames(source, cfg.frames or DEFAULT_FRAMES, cfg.feature_size, input_dir / "frames", say)
        inputs = {n: f"frames/{n}" for n in frames}
        sources = {n: n for n in frames}
        seconds["frames"] = time.perf_counter() - t
    return inputs, sources


def _check_registered(cfg: ProcessConfig, source: Path, names: list[str], registered: list[str],
                      inputs: dict[str, str], sources: dict[str, str], sfm: SfMResult, largest_side: int) -> None:
    """PPONeRFError, with the likely cause and what to try, where too few images got a pose."""
    if len(registered) >= 2 and len(registered) >= cfg.min_registered * len(names):
        return
    failed = [n for n in names if n not in registered]
    why = diagnose([inputs[n] for n in failed], sfm.keypoints, sfm.verified_pairs, bool(sfm.w2c),
                   video=cfg.video is not None, matcher=cfg.matcher, feature_size=cfg.feature_size,
                   largest_side=largest_side)
    raise PPONeRFError(
        f"{source}: registered {len(registered)} of {len(names)} images "
        f"({100 * len(registered) / len(names):.0f} %), fewer than --min-registered "
        f"{100 * cfg.min_registered:.0f} %: {why}; not registered: {_listed([sources[n] for n in failed])}")


def _write_training_copies(cfg: ProcessConfig, photos: PhotoSet | None, registered: list[str],
                           inputs: dict[str, str], tmp: Path, say: Callable[[str], None]) -> dict[str, tuple[int, int]]:
    """The registered images in ``tmp/images`` at ``--max-size``; returns copy name -> its (width, height)."""
    image_dir = tmp / "images"
    if photos is not None:
        write_copies(photos, image_dir, only=set(registered))
        sizes = dict(zip((copy_name(p) for p in photos.paths), photos.copy_sizes))
        return {n: sizes[n] for n in registered}
    image_dir.mkdir(parents=True, exist_ok=True)
    out = {}
    for n in registered:  # the frames COLMAP saw, fitted to --max-size
        rgb = load_rgb(tmp / "colmap" / "input" / inputs[n])
        out[n] = fit_size(rgb.shape[1], rgb.shape[0], cfg.max_size)
        write_png(image_dir / n, resize_rgb(rgb, out[n]))
    say(f"  {len(registered)} copies written")
    return out


def scaled_intrinsics(sfm: SfMResult, colmap_name: str, size: tuple[int, int]) -> dict:
    """The frame's camera as ``transforms.json`` keys, scaled from the image COLMAP saw to its copy's ``size``.
    Distortion works on normalised coordinates, so it does not scale."""
    cam = sfm.cameras[colmap_name]
    fx, fy, cx, cy, k1, k2, p1, p2 = cam.params
    sx, sy = size[0] / cam.width, size[1] / cam.height
    return {"fl_x": fx * sx, "fl_y": fy * sy, "cx": cx * sx, "cy": cy * sy, "w": size[0], "h": size[1],
            "k1": k1, "k2": k2, "p1": p1, "p2": p2}


def _remove(path: Path) -> None:
    import shutil

    if path.is_dir():
        shutil.rmtree(path)
    else:
        path.unlink(missing_ok=True)


def transforms_json(sfm: SfMResult, names: list[str], intrinsics: list[dict], c2w: np.ndarray, norm: Normalization,
                    unregistered: list[str], cfg: ProcessConfig, depth_scale: float | None = None) -> dict:
    """The contents of ``transforms.json`` (module docstring) for the registered ``names``, their
    intrinsics and poses. The intrinsics are also written at the top level where every frame shares them,
    so that a reader of one camera only still reads the file. With ``depth_scale``, each frame names
    its sparse depth map (capture/sparse_depth.py)."""
    shared = intrinsics[0] if all(i == intrinsics[0] for i in intrinsics) else {}
    depth = {} if depth_scale is None else {"depth_scale": depth_scale}
    return {
        "camera_model": "OPENCV",
        **shared,
        "aabb_scale": norm.aabb_scale,
        **depth,
        "colmap_to_world": norm.matrix().tolist(),
        "process_data": {
            "registered": len(names), "images": len(names) + len(unregistered), "unregistered": unregistered,
            "mean_reprojection_error_px": sfm.mean_reprojection_error, "points": sfm.n_points,
            "matcher": cfg.matcher, "feature_size": cfg.feature_size, "max_features": cfg.max_features,
            "first_octave": cfg.first_octave, "guided_matching": cfg.guided_matching,
            "min_pose_inliers": cfg.min_pose_inliers,
            "mean_camera_distance": CAMERA_RADIUS, "pycolmap": sfm.version,
        },
        "frames": [{"file_path": f"images/{n}", "transform_matrix": m.tolist(), **intr,
                    **({} if depth_scale is None else {"depth_file_path": f"depth/{Path(n).stem}.png"})}
                   for n, m, intr in zip(names, c2w, intrinsics)],
    }


def _listed(names: list[str]) -> str:
    shown = ", ".join(names[:_LISTED])
    return shown + (f" and {len(names) - _LISTED} more" if len(names) > _LISTED else "")
