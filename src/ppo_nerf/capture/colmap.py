"""Structure from motion with pycolmap (COLMAP's own Python wheels, CPU): every pycolmap call is here.

SIFT features on the images at their own resolution (COLMAP downsamples, inside the extraction only,
those whose long side exceeds ``feature_size``, COLMAP's default 3200, and keeps the keypoints in the
image's own pixels), at most ``max_features`` per image; matching (``exhaustive``: every pair, for
photos in any order; ``sequential``: each image with its 10 neighbours in name order, and
quadratically farther ones, for a video), geometric verification, then incremental mapping
(COLMAP's defaults; the largest model is kept). Cameras, COLMAP's ``OPENCV`` model (fx fy cx cy k1
k2 p1 p2): one per subfolder of the input (``per_image``: one per image); process-data puts the
images of each size in a folder of their own, so a phone held two ways gives two cameras. Their
focal lengths and distortion are refined in bundle adjustment, the principal point stays at the
image centre (COLMAP's default; it is poorly constrained). Random seeds are fixed, so a run is
repeatable on one machine.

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

from ppo_nerf.capture.sparse_depth import MAX_ERROR_PX
from ppo_nerf.errors import PPONeRFError

MATCHERS = ("exhaustive", "sequential")
CAMERA_MODEL = "OPENCV"
FEATURE_SIZE = 3200
"""COLMAP's own default for the long side SIFT sees (``SiftExtraction.max_image_size``)."""
MAX_FEATURES = 8192
"""COLMAP's own default for the SIFT features kept per image (``SiftExtraction.max_num_features``)."""
MIN_INLIERS = 15
"""COLMAP's default for the inlier matches that make a verified pair (``TwoViewGeometry.min_num_inliers``)."""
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
class SfMCamera:
    """One COLMAP camera: its image size and OPENCV parameters."""

    width: int
    height: int
    params: list[float]  # OPENCV: fx, fy, cx, cy, k1, k2, p1, p2 (pixels; COLMAP's pixel centres at +0.5)


@dataclass
class SfMResult:
    """A reconstruction as plain data: each registered image's camera and pose, the fit, and for every
    image what the steps found (so that a failure can say why)."""

    cameras: dict[str, SfMCamera]  # image name -> its camera (registered images)
    w2c: dict[str, np.ndarray]  # image name -> (3, 4) world-to-camera, OpenCV convention; empty: no model
    mean_reprojection_error: float  # pixels, over every observation of a 3D point
    n_points: int
    keypoints: dict[str, int] = field(default_factory=dict)  # image name -> SIFT features kept
    verified_pairs: dict[str, int] = field(default_factory=dict)  # image name -> pairs with MIN_INLIERS inliers
    seconds: dict[str, float] = field(default_factory=dict)  # features, matching, mapping
    version: str = ""
    observations: dict[str, np.ndarray] = field(default_factory=dict)
    """image name -> (n, 5): pixel x, y of each 3D point seen in it (reprojection error below
    sparse_depth.MAX_ERROR_PX) and the point's x, y, z in COLMAP's world."""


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
                num_threads: int = -1, verbose: bool = False, log: Callable[[str], None] | None = None,
                feature_size: int = FEATURE_SIZE, max_features: int = MAX_FEATURES,
                per_image: bool = False, guided_matching: bool = True, min_pose_inliers: int = 50,
                first_octave: int = -1) -> SfMResult:
    """Runs features, matching and mapping on ``names`` (paths under ``image_dir``, in this order: the
    order the sequential matcher follows) with ``work_dir/database.db``; the largest model goes to
    ``work_dir/sparse/0`` (COLMAP's binary model files). ``w2c`` is empty where no model could be made."""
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
        extraction.max_image_size = feature_size
        extraction.sift.max_num_features = max_features
        extraction.sift.first_octave = first_octave
        mode = pycolmap.CameraMode.PER_IMAGE if per_image else pycolmap.CameraMode.PER_FOLDER
        say(f"  SIFT features of {len(names)} images (long side up to {feature_size} px, up to {max_features} each"
            f"{', from the image doubled' if first_octave < 0 else ''})")
        pycolmap.extract_features(db, image_dir, image_names=list(names), camera_mode=mode,
                                  reader_options=reader, extraction_options=extraction)
        seconds["features"] = time.perf_counter() - t

        t = time.perf_counter()
        matching = pycolmap.FeatureMatchingOptions()
        matching.num_threads = num_threads
        matching.guided_matching = guided_matching
        say(f"  {matcher} matching{', guided by the two-view geometry' if guided_matching else ''}")
        if matcher == "exhaustive":
            pycolmap.match_exhaustive(db, matching_options=matching)
        else:
            pycolmap.match_sequential(db, matching_options=matching)
        seconds["matching"] = time.perf_counter() - t
        keypoints, verified = _database_counts(pycolmap, db)

        t = time.perf_counter()
        options = pycolmap.IncrementalPipelineOptions()
        options.num_threads = num_threads
        options.random_seed = seed
        options.mapper.abs_pose_min_num_inliers = min_pose_inliers
        options.min_model_size = min(options.min_model_size, len(names))  # COLMAP drops models under 10 images
        say("  incremental mapping")
        models = pycolmap.incremental_mapping(db, image_dir, work_dir / "models", options=options)
        seconds["mapping"] = time.perf_counter() - t
    shutil.rmtree(work_dir / "models", ignore_errors=True)  # every model COLMAP made; the largest goes to sparse/0
    if not models:
        return SfMResult(cameras={}, w2c={}, mean_reprojection_error=float("nan"), n_points=0, keypoints=keypoints,
                         verified_pairs=verified, seconds=seconds, version=str(pycolmap.__version__))
    rec = max(models.values(), key=lambda r: r.num_reg_images())
    sparse = work_dir / "sparse" / "0"
    sparse.mkdir(parents=True, exist_ok=True)
    rec.write(sparse)
    return _plain(rec, keypoints, verified, seconds, str(pycolmap.__version__))


def _plain(rec, keypoints: dict, verified: dict, seconds: dict, version: str) -> SfMResult:
    """A pycolmap Reconstruction as an :class:`SfMResult`."""
    bad = [c.model_name for c in rec.cameras.values() if c.model_name != CAMERA_MODEL]
    if bad:
        raise RuntimeError(f"COLMAP made {', '.join(bad)} cameras, not {CAMERA_MODEL}")
    cams = {cid: SfMCamera(int(c.width), int(c.height), [float(v) for v in c.params]) for cid, c in rec.cameras.items()}
    posed = [im for im in rec.images.values() if im.has_pose]
    return SfMResult(cameras={im.name: cams[im.camera_id] for im in posed},
                     w2c={im.name: np.asarray(im.cam_from_world().matrix(), dtype=np.float64) for im in posed},
                     mean_reprojection_error=float(rec.compute_mean_reprojection_error()),
                     n_points=int(rec.num_points3D()), keypoints=keypoints, verified_pairs=verified,
                     seconds=seconds, version=version, observations={im.name: _observations(rec, im) for im in posed})


def _observations(rec, image) -> np.ndarray:
    """The (n, 5) observations of ``SfMResult.observations`` of one image."""
    rows = [(*p.xy, *rec.points3D[p.point3D_id].xyz) for p in image.points2D
            if p.has_point3D() and rec.points3D[p.point3D_id].error < MAX_ERROR_PX]
    return np.asarray(rows, dtype=np.float64).reshape(-1, 5)


def _database_counts(pycolmap, db_path: Path) -> tuple[dict[str, int], dict[str, int]]:
    """Per image name: its SIFT features, and the image pairs it is in that passed geometric verification."""
    db = pycolmap.Database.open(db_path)
    try:
        images = {im.image_id: im.name for im in db.read_all_images()}
        keypoints = {name: int(db.num_keypoints_for_image(i)) for i, name in images.items()}
        verified = dict.fromkeys(images.values(), 0)
        pair_ids, geometries = db.read_two_view_geometries()
        for pair_id, geometry in zip(pair_ids, geometries):
            if len(geometry.inlier_matches) >= MIN_INLIERS:
                for i in pycolmap.pair_id_to_image_pair(pair_id):
                    verified[images[i]] += 1
    finally:
        db.close()
    return keypoints, verified
