"""``ppo-nerf process-data``: photos or a video -> COLMAP poses -> an instant-ngp dataset folder.

The pipeline, top to bottom: check the inputs (headers only) and the output folder, check that
pycolmap imports, then inside a temporary sibling of the output (:mod:`.staging`): the images
(resized copies, :mod:`.photos`, or the sharpest video frames, :mod:`.frames`), structure from
motion (:mod:`.colmap`), the share of images registered, the poses in the project's world
(:mod:`.poses`) and ``transforms.json``; the sibling becomes the output folder only at the end.

The output folder (docs/captures.md):
- ``transforms.json``: instant-ngp / nerfstudio keys that :mod:`ppo_nerf.data.instant_ngp` reads:
  ``camera_model`` OPENCV, ``fl_x fl_y cx cy w h k1 k2 p1 p2`` (one camera), ``aabb_scale`` and
  ``frames`` (``file_path`` ``images/NAME.png``, ``transform_matrix`` camera-to-world, OpenGL),
  in natural name order; besides, ``colmap_to_world`` (the 4x4 similarity from COLMAP's world)
  and ``process_data`` (what was registered, the error, the matcher, pycolmap's version);
- ``images/``: the registered images as 8-bit RGB PNG at the one size;
- ``colmap/sparse/0/``: COLMAP's model (``cameras.bin``, ``images.bin``, ``points3D.bin``).
- ``process_data.json``: the counts, the mean reprojection error, the time of each step, the settings
  and the pycolmap version.
"""

from __future__ import annotations

import os
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ppo_nerf.capture.colmap import MATCHERS, SfMResult, reconstruct, require_pycolmap
from ppo_nerf.capture.frames import extract_frames, probe_video
from ppo_nerf.capture.photos import check_photos, write_copies
from ppo_nerf.capture.poses import CAMERA_RADIUS, Normalization, normalize_poses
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
    """``--images``: a folder of photos (PNG, JPEG, TIFF, BMP, WebP; not its subfolders) of one camera.
    Exactly one of ``images`` and ``video``."""
    video: Path | None = None
    """``--video``: a video file that ffmpeg reads (mp4, mov, mkv, ...)."""
    frames: int | None = None
    """``--frames``: with ``video``, how many frames to keep: the sharpest of each of that many even
    windows of the video (None: ``DEFAULT_FRAMES``, 50; all frames where the video has fewer)."""
    max_size: int | None = None
    """``--max-size``: the long side of the copies at most this many pixels (never enlarged); photos of
    one aspect ratio but different sizes all get the smallest one's size. None: the photos' own size,
    which must then be one for all."""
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


@dataclass
class ProcessResult:
    """What a run did: the counts, the fit, the times; :meth:`summary` is the command's closing line."""

    output: Path
    n_images: int
    registered: list[str]  # copies in images/, in the order of transforms.json
    unregistered: list[str]  # the input files (photos) or frames that got no pose
    mean_reprojection_error: float
    size: tuple[int, int]
    aabb_scale: int
    seconds: dict[str, float] = field(default_factory=dict)  # images or frames, features, matching, mapping, total

    def record(self, cfg: ProcessConfig) -> dict:
        """``process_data.json``: this result, the settings and the versions that made it."""
        import platform

        import pycolmap

        return {"source": str(cfg.images if cfg.images is not None else cfg.video), "matcher": cfg.matcher,
                "frames": cfg.frames, "max_size": cfg.max_size, "seed": cfg.seed, "n_images": self.n_images,
                "registered": len(self.registered), "unregistered": self.unregistered,
                "mean_reprojection_error_px": self.mean_reprojection_error, "size": list(self.size),
                "aabb_scale": self.aabb_scale, "seconds": self.seconds, "pycolmap": pycolmap.__version__,
                "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}}

    def summary(self) -> str:
        steps = ", ".join(f"{k} {v:.1f} s" for k, v in self.seconds.items() if k != "total")
        line = (f"registered {len(self.registered)} of {self.n_images} images, mean reprojection error "
                f"{self.mean_reprojection_error:.2f} px, {self.seconds['total']:.1f} s ({steps}); "
                f"{self.size[0]}x{self.size[1]}, aabb_scale {self.aabb_scale} -> {self.output / 'transforms.json'}")
        if self.unregistered:
            line += f"; not registered: {_listed(self.unregistered)}"
        return line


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
    if photos is None:
        probe_video(source)
    require_pycolmap()

    with staged_folder(output, cfg.overwrite) as tmp:
        image_dir, seconds = tmp / "images", {}
        t = time.perf_counter()
        if photos is not None:
            say(f"process-data: {len(photos.paths)} images from {source}, copied at {photos.size[0]}x{photos.size[1]}")
            names = write_copies(photos, image_dir)
            sources = {n: p.name for n, p in zip(names, photos.paths)}
            seconds["images"] = time.perf_counter() - t
        else:
            say(f"process-data: frames of {source}")
            names = extract_frames(source, cfg.frames or DEFAULT_FRAMES, cfg.max_size, image_dir, log)
            sources = {n: n for n in names}
            seconds["frames"] = time.perf_counter() - t
        if len(names) < 2:
            raise PPONeRFError(f"{source}: {len(names)} image; structure from motion needs at least 2")

        sfm = reconstruct(image_dir, names, tmp / "colmap", cfg.matcher, cfg.seed, cfg.num_threads, cfg.verbose, log)
        registered = [n for n in names if sfm is not None and n in sfm.w2c]
        failed = [sources[n] for n in names if n not in registered]
        if len(registered) < 2 or len(registered) < cfg.min_registered * len(names):
            raise PPONeRFError(
                f"{source}: registered {len(registered)} of {len(names)} images "
                f"({100 * len(registered) / len(names):.0f} %), fewer than --min-registered "
                f"{100 * cfg.min_registered:.0f} %; not registered: {_listed(failed)}")
        seconds.update(sfm.seconds)
        c2w, norm = normalize_poses(np.stack([sfm.w2c[n] for n in registered]))
        for n in names:
            if n not in registered:
                (image_dir / n).unlink()
        (tmp / "colmap" / "database.db").unlink(missing_ok=True)
        write_json(tmp / "transforms.json", transforms_json(sfm, registered, c2w, norm, failed, cfg))
        seconds["total"] = time.perf_counter() - t0
        result = ProcessResult(output=output, n_images=len(names), registered=registered, unregistered=failed,
                               mean_reprojection_error=sfm.mean_reprojection_error, size=(sfm.width, sfm.height),
                               aabb_scale=norm.aabb_scale, seconds=seconds)
        # How these poses were made, beside them: the counts, the fit, the times, the settings.
        write_json(tmp / "process_data.json", result.record(cfg))
    return result


def transforms_json(sfm: SfMResult, names: list[str], c2w: np.ndarray, norm: Normalization,
                    unregistered: list[str], cfg: ProcessConfig) -> dict:
    """The contents of ``transforms.json`` (module docstring) for the registered ``names`` and their poses."""
    fx, fy, cx, cy, k1, k2, p1, p2 = sfm.params
    return {
        "camera_model": "OPENCV",
        "fl_x": fx, "fl_y": fy, "cx": cx, "cy": cy, "w": sfm.width, "h": sfm.height,
        "k1": k1, "k2": k2, "p1": p1, "p2": p2,
        "aabb_scale": norm.aabb_scale,
        "colmap_to_world": norm.matrix().tolist(),
        "process_data": {
            "registered": len(names), "images": len(names) + len(unregistered), "unregistered": unregistered,
            "mean_reprojection_error_px": sfm.mean_reprojection_error, "points": sfm.n_points,
            "matcher": cfg.matcher, "mean_camera_distance": CAMERA_RADIUS, "pycolmap": sfm.version,
        },
        "frames": [{"file_path": f"images/{n}", "transform_matrix": m.tolist()} for n, m in zip(names, c2w)],
    }


def _listed(names: list[str]) -> str:
    shown = ", ".join(names[:_LISTED])
    return shown + (f" and {len(names) - _LISTED} more" if len(names) > _LISTED else "")
