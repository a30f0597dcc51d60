"""Blender / NeRF-synthetic format: ``transforms_{train,val,test}.json``.

Each file has ``camera_angle_x`` (horizontal field of view, radians, in (0, pi)) and ``frames``, each
with a 4x4 camera-to-world ``transform_matrix`` (OpenGL convention) and a ``file_path``
relative to the JSON's folder, usually without extension (``./train/r_0`` ->
``./train/r_0.png``); a path that already names an existing file is used as is.
Intrinsics: focal = 0.5 * W / tan(0.5 * camera_angle_x), principal point at the centre.
Scene box: [-1.5, 1.5]^3.

This module also holds the JSON helpers shared with the instant-ngp parser.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from ppo_nerf.data.cameras import c2w_problem
from ppo_nerf.errors import DatasetError

BLENDER_AABB = np.array([[-1.5, -1.5, -1.5], [1.5, 1.5, 1.5]], dtype=np.float32)
IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".PNG", ".JPG", ".JPEG")


@dataclass
class ParsedSplit:
    """What a parser reads from the JSON, before any image is opened.

    Intrinsics are per frame and may be None where they derive from the image size:
    ``fl_x``/``fl_y`` in pixels, ``angle_x``/``angle_y`` fields of view in radians,
    ``cx``/``cy`` in pixels (None: image centre), ``w``/``h`` the size the intrinsics refer
    to (None: the image's own size).
    """

    json_path: Path
    image_paths: list[Path]
    names: list[str]
    c2w: np.ndarray  # (N, 4, 4) float32
    fl_x: list[float | None]
    fl_y: list[float | None]
    angle_x: list[float | None]
    angle_y: list[float | None]
    cx: list[float | None]
    cy: list[float | None]
    w: list[float | None]
    h: list[float | None]
    distortion: np.ndarray | None  # (N, 4) k1 k2 p1 p2 or None
    aabb: np.ndarray  # (2, 3) float32
    aabb_scale: float = 1.0  # instant-ngp's: the box is this many times the object's (1.5 half-size)
    depth_paths: list[Path | None] | None = None  # each frame's 16-bit depth map (instant-ngp format), None: none
    depth_scale: float = 1.0  # a depth map's value / depth_scale = distance along the unit ray


def read_json(path: Path) -> dict:
    """Reads a transforms JSON; DatasetError names the file and, for syntax errors, the place."""
    try:
        text = path.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as e:
        raise DatasetError(f"{path}: cannot read file ({getattr(e, 'strerror', None) or e})") from None
    try:
        data = json.loads(text)
    except json.JSONDecodeError as e:
        raise DatasetError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    if not isinstance(data, dict):
        raise DatasetError(f"{path}: expected a JSON object at the top level, got {type(data).__name__}")
    return data


def get_frames(data: dict, json_path: Path) -> list:
    if "frames" not in data:
        raise DatasetError(f"{json_path}: missing key 'frames'")
    frames = data["frames"]
    if not isinstance(frames, list):
        raise DatasetError(f"{json_path}: 'frames' must be a list, got {type(frames).__name__}")
    if not frames:
        raise DatasetError(f"{json_path}: the split has no frames")
    for i, fr in enumerate(frames):
        if not isinstance(fr, dict):
            raise DatasetError(f"{json_path}: frame {i} is not a JSON object")
    return frames


def frame_key(frame: dict, key: str, index: int, json_path: Path):
    if key not in frame:
        raise DatasetError(f"{json_path}: frame {index} is missing key '{key}'")
    return frame[key]


def parse_number(value, what: str, json_path: Path, positive: bool = False, below: float | None = None) -> float:
    """A finite number; ``positive``: > 0; ``below``: < that bound (a field of view below pi)."""
    try:
        x = float(value)
    except (TypeError, ValueError, OverflowError):  # OverflowError: a JSON integer beyond float range
        raise DatasetError(f"{json_path}: {what} must be a number, got {_short(value)}") from None
    if not math.isfinite(x):
        raise DatasetError(f"{json_path}: {what} is not finite ({_short(value)})")
    if positive and x <= 0:
        raise DatasetError(f"{json_path}: {what} must be positive, got {_short(value)}")
    if below is not None and x >= below:
        raise DatasetError(f"{json_path}: {what} must be below {below:.6g}, got {_short(value)}")
    return x


def to_float32(values, what: str, json_path: Path) -> np.ndarray:
    """``values`` as a float32 array; DatasetError where one is beyond float32's range (a focal length of
    1e39 is a finite float64 and an infinite float32)."""
    with np.errstate(over="ignore"):
        a = np.asarray(values, dtype=np.float32)
    if not np.isfinite(a).all():
        raise DatasetError(f"{json_path}: {what} beyond float32's range")
    return a


def _short(value) -> str:
    """repr() of a value out of the JSON, cut to 60 characters (a 10**400 has 401 digits)."""
    r = repr(value)
    return r if len(r) <= 60 else r[:57] + "..."


def parse_matrix(frame: dict, index: int, json_path: Path) -> np.ndarray:
    """The frame's ``transform_matrix`` as a finite (4, 4) float32 array."""
    m = frame_key(frame, "transform_matrix", index, json_path)
    where = f"frame {index} ({frame.get('file_path', '?')})"
    try:
        a = np.asarray(m, dtype=np.float64)
    except (TypeError, ValueError, OverflowError):  # OverflowError: an integer beyond float range
        raise DatasetError(f"{json_path}: {where}: transform_matrix is not a 4x4 matrix of numbers") from None
    if a.shape != (4, 4):
        raise DatasetError(f"{json_path}: {where}: transform_matrix must be 4x4, got shape {a.shape}")
    problem = c2w_problem(a)
    if problem:
        raise DatasetError(f"{json_path}: {where}: transform_matrix {problem}")
    return a.astype(np.float32)


def resolve_image(root: Path, file_path) -> Path:
    """The image a ``file_path`` names: as is if it exists, else with a .png/.jpg suffix added."""
    p = root / str(file_path)
    if p.is_file():
        return p
    for suffix in IMAGE_SUFFIXES:
        q = p.with_name(p.name + suffix)
        if q.is_file():
            return q
    return p if p.suffix in IMAGE_SUFFIXES else p.with_name(p.name + ".png")


def frame_name(path: Path) -> str:
    return path.stem if path.suffix in IMAGE_SUFFIXES else path.name


def parse_frame(frame: dict, index: int, json_path: Path) -> tuple[Path, str, np.ndarray]:
    """A frame's image path, its name and its camera-to-world matrix (4, 4); the format's own keys
    (intrinsics, distortion) are the caller's."""
    fp = frame_key(frame, "file_path", index, json_path)
    c2w = parse_matrix(frame, index, json_path)
    try:
        path = resolve_image(json_path.parent, fp)
    except (OSError, ValueError) as e:  # a name too long for the file system; "/" (no name to add .png to)
        raise DatasetError(f"{json_path}: frame {index}: file_path {_short(fp)} names no possible image file "
                           f"({getattr(e, 'strerror', None) or e})") from None
    return path, frame_name(path), c2w


def parse_blender(folder: Path, split: str) -> ParsedSplit:
    json_path = folder / f"transforms_{split}.json"
    data = read_json(json_path)
    if "camera_angle_x" not in data:
        raise DatasetError(f"{json_path}: missing key 'camera_angle_x'")
    angle_x = parse_number(data["camera_angle_x"], "camera_angle_x", json_path, positive=True, below=math.pi)
    frames = get_frames(data, json_path)
    paths, names, mats = [], [], []
    for i, fr in enumerate(frames):
        path, name, c2w = parse_frame(fr, i, json_path)
        paths.append(path)
        names.append(name)
        mats.append(c2w)
    n = len(frames)
    none = [None] * n
    return ParsedSplit(
        json_path=json_path,
        image_paths=paths,
        names=names,
        c2w=np.stack(mats),
        fl_x=list(none),
        fl_y=list(none),
        angle_x=[angle_x] * n,
        angle_y=list(none),
        cx=list(none),
        cy=list(none),
        w=list(none),
        h=list(none),
        distortion=None,
        aabb=BLENDER_AABB.copy(),
    )
