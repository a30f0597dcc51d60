"""A folder of photos: which files, their sizes, one output size, the resized copies.

Photos are read with Pillow (imageio's own dependency), turned upright by their EXIF orientation
(as a phone's gallery shows them) and converted to 8-bit RGB. Every check here reads the headers
only, so a bad folder fails before anything is written or decoded.
"""

from __future__ import annotations

import re
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppo_nerf.data.images import write_png
from ppo_nerf.errors import PPONeRFError

PHOTO_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".webp")
ASPECT_TOLERANCE = 0.01
"""Relative difference of aspect ratios (width / height) that --max-size still resizes to one size."""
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


def photo_size(path: Path) -> tuple[int, int]:
    """(width, height) of a photo as shown upright (EXIF orientation applied), from its header."""
    from PIL import Image

    try:
        with Image.open(path) as im:
            w, h = im.size
            orientation = im.getexif().get(274, 1)
    except Exception as e:  # noqa: BLE001 - Pillow raises many kinds for a bad file
        raise PPONeRFError(f"{path}: not a readable image ({first_line(e)})") from None
    return (h, w) if orientation in _SWAPS_SIDES else (w, h)


def fit_size(width: int, height: int, max_size: int | None) -> tuple[int, int]:
    """(width, height) scaled down so the long side is at most ``max_size`` (never up), sides rounded, at least 1."""
    if max_size is None or max(width, height) <= max_size:
        return width, height
    s = max_size / max(width, height)
    return max(1, round(width * s)), max(1, round(height * s))


def output_size(paths: list[Path], sizes: list[tuple[int, int]], max_size: int | None) -> tuple[int, int]:
    """The one size every copy gets. Without ``max_size`` the photos must share one size; with it,
    one aspect ratio (within ``ASPECT_TOLERANCE``), and the copies get the smallest photo's size
    fitted to ``max_size``."""
    w0, h0 = sizes[0]
    if max_size is None:
        for p, (w, h) in zip(paths, sizes):
            if (w, h) != (w0, h0):
                raise PPONeRFError(f"{p}: image is {w}x{h} but {paths[0].name} is {w0}x{h0}; all images must have "
                                   f"one size (--max-size PX resizes images of one aspect ratio to one size)")
        return w0, h0
    for p, (w, h) in zip(paths, sizes):
        if abs((w / h) / (w0 / h0) - 1.0) > ASPECT_TOLERANCE:
            raise PPONeRFError(f"{p}: image is {w}x{h} but {paths[0].name} is {w0}x{h0}; the images must share "
                               f"one aspect ratio (one camera), even with --max-size")
    smallest = min(range(len(sizes)), key=lambda i: sizes[i][0] * sizes[i][1])
    return fit_size(*sizes[smallest], max_size)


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
    """The photos of ``--images DIR`` after the checks: their paths in natural order and the one size of the copies."""

    paths: list[Path]
    size: tuple[int, int]  # (width, height) of every copy


def check_photos(folder: Path, max_size: int | None) -> PhotoSet:
    """Lists the photos and checks their sizes (headers only); PPONeRFError names the first bad file."""
    paths = list_photos(folder)
    sizes = [photo_size(p) for p in paths]
    return PhotoSet(paths=paths, size=output_size(paths, sizes, max_size))


def write_copies(photos: PhotoSet, out_dir: Path) -> list[str]:
    """Writes every photo as ``out_dir/STEM.png`` at the set's size; returns the file names, in order."""
    out_dir.mkdir(parents=True, exist_ok=True)
    names = []
    for p in photos.paths:
        name = f"{p.stem}.png"
        write_png(out_dir / name, load_rgb(p, photos.size))
        names.append(name)
    return names


def first_line(e: BaseException) -> str:
    """An exception's message cut to its first line and 200 characters, for a one-line error."""
    text = str(e).strip()
    return text.splitlines()[0][:200] if text else type(e).__name__
