"""Structure from motion with pycolmap (COLMAP's own Python wheels, CPU): every pycolmap call is here.

SIFT features (COLMAP's defaults: up to 8192 per image), matching (``exhaustive``: every pair,
for photos in any order; ``sequential``: each image with its 10 neighbours in name order, and
quadratically farther ones, for a video), geometric verification, then incremental mapping
(COLMAP's defaults; the largest model is kept). One shared camera, COLMAP's ``OPENCV`` model
(fx fy cx cy k1 k2 p1 p2): the focal lengths and distortion are refined in bundle adjustment,
the principal point stays at the image centre (COLMAP's default; it is poorly constrained).
Random seeds are fixed, so a run is repeatable on one machine.

What comes back is plain data (:class:`SfMResult`): no pycolmap object leaves this module.
"""

from __future__ import annotations

import contextlib
import shutil
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable

import numpy as np

from ppo_nerf.errors import PPONeRFError

MATCHERS = ("exhaustive", "sequential")
CAMERA_MODEL = "OPENCV"
INSTALL_HINT = "pip install -e '.[colmap]'"


def require_pycolmap():
    """The pycolmap module; PPONeRFError saying which extra to install where it cannot be imported."""
    try:
        import pycolmap
    except ImportError as e:
        raise PPONeRFError(f"process-data needs pycolmap, which cannot be imported ({e}): {INSTALL_HINT} "
                           f"(or pip install 'pycolmap>=4.0')") from None
    return pycolmap


@dataclass
class SfMResult:
    """A reconstruction as plain data: the shared camera, each registered image's pose, the fit."""

    width: int
    height: int
    params: list[float]  # OPENCV: fx, fy, cx, cy, k1, k2, p1, p2 (pixels; COLMAP's pixel centres at +0.5)
    w2c: dict[str, np.ndarray]  # image name -> (3, 4) world-to-camera, OpenCV convention
    mean_reprojection_error: float  # pixels, over every observation of a 3D point
    n_points: int
    seconds: dict[str, float] = field(default_factory=dict)  # features, matching, mapping
    version: str = ""


@contextlib.contextmanager
def _quiet(pycolmap, verbose: bool):
    """COLMAP logs every step through glog on stderr; errors only unless ``verbose``."""
    old = pycolmap.logging.minloglevel
    if not verbose:
        pycolmap.logging.minloglevel = 2  # ERROR
    try:
        yield
    finally:
        pycolmap.logging.minloglevel = old


def reconstruct(image_dir: Path, names: list[str], work_dir: Path, matcher: str = "exhaustive", seed: int = 0,
                num_threads: int = -1, verbose: bool = False,
                log: Callable[[str], None] | None = None) -> SfMResult | None:
    """Runs features, matching and mapping on ``names`` (files in ``image_dir``, in this order: the
    order the sequential matcher follows) with ``work_dir/database.db``; the largest model goes to
    ``work_dir/sparse/0`` (COLMAP's binary model files). None where no model could be made at all."""
    if matcher not in MATCHERS:
        raise PPONeRFError(f"unknown matcher {matcher!r} (expected one of {', '.join(MATCHERS)})")
    pycolmap = require_pycolmap()
    work_dir.mkdir(parents=True, exist_ok=True)
    db = work_dir / "database.db"
    seconds: dict[str, float] = {}
    say = log or (lambda _: None)
    with _quiet(pycolmap, verbose):
        pycolmap.set_random_seed(seed)
        t = time.perf_counter()
        reader = pycolmap.ImageReaderOptions()
        reader.camera_model = CAMERA_MODEL
        extraction = pycolmap.FeatureExtractionOptions()
        extraction.num_threads = num_threads
        say(f"  SIFT features of {len(names)} images")
        pycolmap.extract_features(db, image_dir, image_names=list(names), camera_mode=pycolmap.CameraMode.SINGLE,
                                  reader_options=reader, extraction_options=extraction)
        seconds["features"] = time.perf_counter() - t

        t = time.perf_counter()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = num_threads
        say(f"  {matcher} matching")
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=matching)
        else:
            pycolmap.match_sequential(db, matching_options=matching)
        seconds["matching"] = time.perf_counter() - t

        t = time.perf_counter()
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = num_threads
        options.random_seed = seed
        options.min_model_size = min(options.min_model_size, len(names))  # COLMAP drops models under 10 images
        say("  incremental mapping")
        models = pycolmap.incremental_mapping(db, image_dir, work_dir / "models", options=options)
        seconds["mapping"] = time.perf_counter() - t
    if not models:
        return None
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    sparse = work_dir / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write(sparse)
    shutil.rmtree(work_dir / "models", ignore_errors=True)  # every model COLMAP made; the largest is in sparse/0
    cams = list(rec.cameras.values())
    if len(cams) != 1 or cams[0].model_name != CAMERA_MODEL:
        raise RuntimeError(f"COLMAP made {len(cams)} cameras ({', '.join(c.model_name for c in cams)}), "
                           f"not one {CAMERA_MODEL} camera")
    cam = cams[0]
    w2c = {im.name: np.asarray(im.cam_from_world().matrix(), dtype=np.float64)
           for im in rec.images.values() if im.has_pose}
    return SfMResult(width=int(cam.width), height=int(cam.height), params=[float(v) for v in cam.params],
                     w2c=w2c, mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
                     n_points=int(rec.num_points3D()), seconds=seconds, version=str(pycolmap.__version__))
