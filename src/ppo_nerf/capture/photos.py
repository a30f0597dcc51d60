"""A folder of photos: which files, their sizes, the inputs COLMAP reads, the resized copies.

Photos are read with Pillow (imageio's own dependency), turned upright by their EXIF orientation
(as a phone's gallery shows them) and converted to 8-bit RGB. Every check here reads the headers
only, so a bad folder fails before anything is written or decoded. Photos may differ in size and
orientation: each copy is its own photo fitted to ``--max-size``, and COLMAP gets one camera per
size (:func:`write_feature_inputs`).
"""

from __future__ import annotations

import os
import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppo_nerf.data.images import write_png
from ppo_nerf.errors import PPONeRFError

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
COLMAP_READS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
"""Suffixes COLMAP itself reads: an upright photo of one of these goes to COLMAP as it is (a link)."""
_SWAPS_SIDES = (5, 6, 7, 8)  # EXIF orientations that turn the image a quarter


def natural_key(name: str) -> list:
    """Sort key that orders the numbers inside names by value: IMG_9 before IMG_10."""
    return [int(part) if part.isdigit() else part.lower() for part in re.split(r"(\d+)", name)]


def list_photos(folder: Path) -> list[Path]:
    """The photos directly in ``folder`` (by suffix, hidden files left out), in natural name order."""
    folder = Path(folder)
    if not folder.is_dir():
        raise PPONeRFError(f"{folder}: not a folder of images" if folder.exists() else f"{folder}: folder not found")
    try:
        entries = list(folder.iterdir())
    except OSError as e:
        raise PPONeRFError(f"{folder}: cannot read the folder ({e.strerror or e})") from None
    photos = sorted((p for p in entries if p.is_file() and not p.name.startswith(".")
                     and p.suffix.lower() in PHOTO_SUFFIXES), key=lambda p: natural_key(p.name))
    if not photos:
        raise PPONeRFError(f"{folder}: no images (looked for {', '.join(PHOTO_SUFFIXES)})")
    stems: dict[str, Path] = {}
    for p in photos:
        other = stems.setdefault(p.stem.lower(), p)
        if other is not p:
            raise PPONeRFError(f"{p}: same name as {other.name} but for the suffix (both would be "
                               f"images/{p.stem}.png); rename one")
    return photos


def photo_header(path: Path) -> tuple[tuple[int, int], int]:
    """((width, height) as shown upright, EXIF orientation 1..8) of a photo, from its header."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
            orientation = int(im.getexif().get(274, 1) or 1)
    except Exception as e:  # noqa: BLE001 - Pillow raises many kinds for a bad file
        raise PPONeRFError(f"{path}: not a readable image ({first_line(e)})") from None
    return ((h, w) if orientation in _SWAPS_SIDES else (w, h)), orientation


def photo_size(path: Path) -> tuple[int, int]:
    """(width, height) of a photo as shown upright (EXIF orientation applied), from its header."""
    return photo_header(path)[0]


def fit_size(width: int, height: int, max_size: int | None) -> tuple[int, int]:
    """(width, height) scaled down so the long side is at most ``max_size`` (never up), sides rounded, at least 1."""
    if max_size is None or max(width, height) <= max_size:
        return width, height
    s = max_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def load_rgb(path: Path, size: tuple[int, int] | None = None) -> np.ndarray:
    """A photo upright as uint8 RGB (H, W, 3), resized to ``size`` (width, height) where it differs
    (Lanczos, which low-passes when it shrinks)."""
    from PIL import Image, ImageOps

    try:
        with Image.open(path) as im:
            im = ImageOps.exif_transpose(im).convert("RGB")
            if size is not None and im.size != tuple(size):
                im = im.resize(tuple(size), Image.Resampling.LANCZOS)
            return np.asarray(im)
    except Exception as e:  # noqa: BLE001 - a truncated or undecodable file
        raise PPONeRFError(f"{path}: not a readable image ({first_line(e)})") from None


def resize_rgb(rgb: np.ndarray, size: tuple[int, int]) -> np.ndarray:
    """uint8 RGB (H, W, 3) resized to ``size`` (width, height) with Lanczos; unchanged where it has that size."""
    from PIL import Image

    if (rgb.shape[1], rgb.shape[0]) == tuple(size):
        return rgb
    return np.asarray(Image.fromarray(rgb).resize(tuple(size), Image.Resampling.LANCZOS))


@dataclass
class PhotoSet:
    """The photos of ``--images DIR`` after the checks: paths in natural order, each one's upright size,
    EXIF orientation and the size of its copy."""

    paths: list[Path]
    sizes: list[tuple[int, int]]  # (width, height) upright, as the files are
    orientations: list[int]  # EXIF orientation (1: upright as stored)
    copy_sizes: list[tuple[int, int]]  # (width, height) of each copy: its size fitted to --max-size

    @property
    def distinct_copy_sizes(self) -> list[tuple[int, int]]:
        return sorted(set(self.copy_sizes), key=self.copy_sizes.index)


def check_photos(folder: Path, max_size: int | None) -> PhotoSet:
    """Lists the photos and reads their sizes (headers only); PPONeRFError names the first bad file."""
    paths = list_photos(folder)
    headers = [photo_header(p) for p in paths]
    sizes = [size for size, _ in headers]
    return PhotoSet(paths=paths, sizes=sizes, orientations=[o for _, o in headers],
                    copy_sizes=[fit_size(w, h, max_size) for w, h in sizes])


def copy_name(path: Path) -> str:
    """The name of a photo's copy in the dataset's ``images/``."""
    return f"{path.stem}.png"


def write_feature_inputs(photos: PhotoSet, out_dir: Path, feature_size: int) -> dict[str, str]:
    """What COLMAP reads: each photo in ``out_dir/WxH/`` (its upright size, so one COLMAP camera per
    size), as a link to the file itself where COLMAP can read it as it is (upright as stored, a
    suffix COLMAP reads: its EXIF focal length then seeds the camera), else as an upright PNG fitted
    to ``feature_size``. Returns copy name -> the path under ``out_dir`` that COLMAP is given."""
    inputs = {}
    for p, (w, h), orientation in zip(photos.paths, photos.sizes, photos.orientations):
        as_is = orientation == 1 and p.suffix.lower() in COLMAP_READS
        size = (w, h) if as_is else fit_size(w, h, feature_size)
        rel = f"{size[0]}x{size[1]}/{p.name if as_is else copy_name(p)}"
        (out_dir / rel).parent.mkdir(parents=True, exist_ok=True)
        if as_is:
            os.symlink(p.resolve(), out_dir / rel)
        else:
            write_png(out_dir / rel, load_rgb(p, size))
        inputs[copy_name(p)] = rel
    return inputs


def write_copies(photos: PhotoSet, out_dir: Path, only: set[str] | None = None) -> list[str]:
    """Writes each photo (those named in ``only``, where given) as ``out_dir/STEM.png`` at its copy size;
    returns the file names, in order."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for p, size in zip(photos.paths, photos.copy_sizes):
        name = copy_name(p)
        if only is None or name in only:
            write_png(out_dir / name, load_rgb(p, size))
            names.append(name)
    return names


def first_line(e: BaseException) -> str:
    """An exception's message cut to its first line and 200 characters, for a one-line error."""
    text = str(e).strip()
    return text.splitlines()[0][:200] if text else type(e).__name__
