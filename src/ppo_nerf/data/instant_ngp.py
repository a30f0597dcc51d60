"""instant-ngp / nerfstudio format: one ``transforms.json``.

Intrinsics ``fl_x fl_y cx cy w h`` sit at the top level or per frame (a frame's own value
overrides the top level); ``camera_angle_x`` / ``camera_angle_y`` (radians) may replace
``fl_x`` / ``fl_y``. A missing ``fl_y`` equals ``fl_x`` (and vice versa); a missing principal
point is the image centre. Focal lengths and ``w``/``h`` must be positive, fields of view in
(0, pi), every value finite in float32. Where ``w``/``h`` differ from the image's size,
intrinsics are scaled to the image. Distortion ``k1 k2 p1 p2`` (OpenCV radial-tangential, missing ones 0),
top level or per frame. ``file_path`` is relative to the JSON's folder, with extension
(JPEG or PNG). A frame's optional ``depth_file_path`` names a 16-bit PNG of distances along each
pixel's unit ray, ``value / depth_scale`` (top-level ``depth_scale``, default 1000), 0 where unknown:
make-scene's true depth, process-data's sparse depth from COLMAP's points. Poses are camera-to-world in the OpenGL convention, like Blender's.

Splits (the file has none): ``test`` = every 8th frame in file order (indices 0, 8, 16, ...),
``train`` = the others, ``val`` = the same frames as ``test``, ``all`` = every frame.

Scene box: instant-ngp rescales and offsets the poses into a unit cube centred at 0.5
(scale 0.33) and grows it by ``aabb_scale``. Here poses stay in world units and the box is
centred at the origin with half-size ``1.5 * aabb_scale`` (default ``aabb_scale`` 1, which
gives Blender's [-1.5, 1.5]^3).
"""

from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ppo_nerf.data.blender import ParsedSplit, get_frames, parse_frame, parse_number, read_json, to_float32
from ppo_nerf.errors import DatasetError

SPLITS = ("train", "val", "test", "all")
TEST_EVERY = 8
_DISTORTION_KEYS = ("k1", "k2", "p1", "p2")
# Range of each key beside finiteness (parse_number's keywords): focal lengths and sizes are positive,
# fields of view in (0, pi); a zero focal or angle used to divide by zero, a negative one to mirror
# the image. cx, cy and the distortion coefficients may be any finite number.
_POSITIVE = {"positive": True}
_ANGLE = {"positive": True, "below": math.pi}
_RANGES = {"fl_x": _POSITIVE, "fl_y": _POSITIVE, "w": _POSITIVE, "h": _POSITIVE, "aabb_scale": _POSITIVE,
           "depth_scale": _POSITIVE,
           "camera_angle_x": _ANGLE, "camera_angle_y": _ANGLE}


def split_indices(n: int, split: str) -> list[int]:
    """Frame indices of ``split`` among ``n`` frames in file order."""
    if split in ("test", "val"):
        return list(range(0, n, TEST_EVERY))
    if split == "train":
        return [i for i in range(n) if i % TEST_EVERY != 0]
    return list(range(n))


def parse_instant_ngp(folder: Path, split: str) -> ParsedSplit:
    json_path = folder / "transforms.json"
    if split not in SPLITS:
        raise DatasetError(f"{json_path}: unknown split '{split}' (expected one of {', '.join(SPLITS)})")
    data = read_json(json_path)
    frames = get_frames(data, json_path)

    def value(frame: dict, i: int, key: str) -> float | None:
        if key in frame:
            return parse_number(frame[key], f"frame {i} '{key}'", json_path, **_RANGES.get(key, {}))
        if key in data:
            return parse_number(data[key], f"'{key}'", json_path, **_RANGES.get(key, {}))
        return None

    aabb_scale = value({}, -1, "aabb_scale")
    half = 1.5 * (1.0 if aabb_scale is None else aabb_scale)

    rows = {k: [] for k in ("fl_x", "fl_y", "angle_x", "angle_y", "cx", "cy", "w", "h")}
    paths, names, mats, dists = [], [], [], []
    any_distortion = False
    for i, fr in enumerate(frames):
        path, name, c2w = parse_frame(fr, i, json_path)
        paths.append(path)
        names.append(name)
        mats.append(c2w)
        for key, src in (("fl_x", "fl_x"), ("fl_y", "fl_y"), ("angle_x", "camera_angle_x"),
                         ("angle_y", "camera_angle_y"), ("cx", "cx"), ("cy", "cy"), ("w", "w"), ("h", "h")):
            rows[key].append(value(fr, i, src))
        if all(rows[k][-1] is None for k in ("fl_x", "fl_y", "angle_x", "angle_y")):
            raise DatasetError(f"{json_path}: frame {i} is missing key 'fl_x' (or 'camera_angle_x'), "
                               "neither in the frame nor at the top level")
        d = [value(fr, i, k) for k in _DISTORTION_KEYS]
        any_distortion |= any(x is not None and x != 0.0 for x in d)
        dists.append([0.0 if x is None else x for x in d])

    depth_paths = [folder / fr["depth_file_path"] if isinstance(fr.get("depth_file_path"), str) else None
                   for fr in frames]
    keep = split_indices(len(frames), split)
    if not keep:
        raise DatasetError(f"{json_path}: split '{split}' has no frames ({len(frames)} frames in the file, "
                           f"test = every {TEST_EVERY}th)")
    pick = lambda xs: [xs[i] for i in keep]  # noqa: E731
    return ParsedSplit(
        json_path=json_path,
        image_paths=pick(paths),
        names=pick(names),
        c2w=np.stack(mats)[keep],
        **{k: pick(v) for k, v in rows.items()},
        distortion=to_float32(dists, "distortion k1 k2 p1 p2", json_path)[keep] if any_distortion else None,
        aabb=to_float32([[-half] * 3, [half] * 3], "the scene box (1.5 * aabb_scale)", json_path),
        aabb_scale=1.0 if aabb_scale is None else float(aabb_scale),
        depth_paths=pick(depth_paths) if any(p is not None for p in depth_paths) else None,
        depth_scale=value({}, -1, "depth_scale") or 1000.0,
    )
