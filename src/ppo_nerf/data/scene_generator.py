"""A procedural test scene rendered by analytic ray casting into the Blender format (inside a
room: the instant-ngp format).

Backs ``ppo-nerf make-scene --output DIR [--resolution R] [--views N] [--seed S] [--environment]``.

The object sits inside [-1.5, 1.5]^3 (Blender world, +z up): a checker-textured sphere, a
stripe-textured box, a ring-striped cylinder with caps, all on a checkered base slab, so
views have texture detail and occlusion. Shading: Lambertian with one directional light
and hard shadows, plus a white Blinn-Phong highlight (view dependent). The background is
transparent (alpha = 0). Pixels are 2x2 supersampled (box filter on premultiplied colour).

Output (``DIR``):
- ``transforms_{train,val,test}.json``: ``camera_angle_x``, ``depth_scale``, and frames with
  ``file_path`` (``./train/r_0``), ``depth_file_path`` and a 4x4 ``transform_matrix``;
- ``{split}/r_{i}.png``: 8-bit RGBA;
- ``{split}/r_{i}_depth.png``: 16-bit grey depth, the distance along the (unit) ray to the
  first hit, averaged over the pixel's covered sub-samples: ``depth = value / depth_scale``
  in world units (``depth_scale`` = 5000, so up to 13.1 units at 0.2 mm steps); 0 where no
  sub-sample hits (background).

Cameras: radius 4 on the upper hemisphere (elevation 10 to 75 degrees, uniform azimuth,
drawn with ``numpy.random.default_rng(seed)``), looking at the origin, +z up.

``make_environment_scene`` (``make-scene --environment``) puts the same object inside a textured
room (:mod:`ppo_nerf.data.environment`): every pixel opaque, the stand-in for a real capture, seen
by a phone-like 60-degree camera from a spiral path around the object (radius 4, elevation 10 to
75 degrees, ``round(sqrt(N / 4))`` turns, the start drawn from the seed). It is
written in the instant-ngp format, since only that format's loader grows the scene box
(``aabb_scale`` 4: [-6, 6]^3, which holds the room; Blender's box is fixed at [-1.5, 1.5]^3 and
would leave the walls outside it):
- ``transforms.json``: ``fl_x fl_y cx cy w h``, ``aabb_scale`` 4, ``depth_scale`` and frames with
  ``file_path`` (``images/r_0.png``), ``depth_file_path`` (``depth/r_0.png``) and the ground-truth
  ``transform_matrix`` (every 8th frame is the test split, as the format's loader reads it);
- ``images/r_{i}.png``: 8-bit RGB, nothing else in that folder (``process-data --images DIR/images``);
- ``depth/r_{i}.png``: 16-bit depth as above, the room included (no 0 anywhere).
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import numpy as np
import torch

from ppo_nerf.data.cameras import focal_from_fov, look_at
from ppo_nerf.data.environment import ROOM_AABB_SCALE, room_hit
from ppo_nerf.data.images import downscale_area, write_png

CAMERA_ANGLE_X = 0.6911112070083618  # same field of view as NeRF-synthetic
ENVIRONMENT_FOV_X = math.pi / 3  # 60 degrees, near a phone's main camera; SfM is better conditioned than at 40
CAMERA_RADIUS = 4.0
DEPTH_SCALE = 5000.0
SUPERSAMPLE = 2
_LIGHT = np.array([0.45, 0.3, 1.0]) / np.linalg.norm([0.45, 0.3, 1.0])
_AMBIENT = 0.25
_SHININESS = 48.0


# ----------------------------------------------------------------------------- primitives
# Each returns t (R,) (inf where missed) and normals (R, 3) for rays o + t d, t > eps.

_EPS = 1e-4


def _sphere(o, d, center, radius):
    oc = o - center
    b = np.einsum("ij,ij->i", oc, d)
    c = np.einsum("ij,ij->i", oc, oc) - radius * radius
    disc = b * b - c
    sq = np.sqrt(np.maximum(disc, 0.0))
    t0, t1 = -b - sq, -b + sq
    t = np.where(t0 > _EPS, t0, np.where(t1 > _EPS, t1, np.inf))
    t = np.where(disc >= 0, t, np.inf)
    n = (o + np.where(np.isfinite(t), t, 0.0)[:, None] * d - center) / radius
    return t, n


def _box(o, d, lo, hi):
    with np.errstate(divide="ignore", invalid="ignore"):
        inv = 1.0 / d
        ta, tb = (lo - o) * inv, (hi - o) * inv
    ta, tb = np.nan_to_num(ta, nan=-np.inf), np.nan_to_num(tb, nan=np.inf)
    tmin, tmax = np.minimum(ta, tb), np.maximum(ta, tb)
    t_near, t_far = tmin.max(axis=1), tmax.min(axis=1)
    t = np.where(t_near > _EPS, t_near, t_far)
    t = np.where((t_far >= t_near) & (t > _EPS), t, np.inf)
    p = o + np.where(np.isfinite(t), t, 0.0)[:, None] * d
    centre, half = (lo + hi) / 2, (hi - lo) / 2
    q = (p - centre) / half
    axis = np.abs(q).argmax(axis=1)
    n = np.zeros_like(p)
    n[np.arange(len(p)), axis] = np.sign(q[np.arange(len(p)), axis])
    return t, n


def _cylinder(o, d, center, radius, half_height):
    """Vertical (z) capped cylinder."""
    oc = o - center
    a = d[:, 0] ** 2 + d[:, 1] ** 2
    b = oc[:, 0] * d[:, 0] + oc[:, 1] * d[:, 1]
    c = oc[:, 0] ** 2 + oc[:, 1] ** 2 - radius * radius
    disc = b * b - a * c
    sq = np.sqrt(np.maximum(disc, 0.0))
    a_safe = np.where(a > 1e-12, a, 1.0)
    best = np.full(len(o), np.inf)
    normal = np.zeros_like(o)
    for t_side in ((-b - sq) / a_safe, (-b + sq) / a_safe):
        z = oc[:, 2] + t_side * d[:, 2]
        ok = (disc >= 0) & (a > 1e-12) & (t_side > _EPS) & (np.abs(z) <= half_height) & (t_side < best)
        best = np.where(ok, t_side, best)
        pn = oc + t_side[:, None] * d
        side_n = np.stack([pn[:, 0], pn[:, 1], np.zeros(len(o))], axis=1) / radius
        normal = np.where(ok[:, None], side_n, normal)
    with np.errstate(divide="ignore", invalid="ignore"):
        for zc, nz in ((half_height, 1.0), (-half_height, -1.0)):
            t_cap = (zc - oc[:, 2]) / d[:, 2]
            px, py = oc[:, 0] + t_cap * d[:, 0], oc[:, 1] + t_cap * d[:, 1]
            ok = np.isfinite(t_cap) & (t_cap > _EPS) & (px * px + py * py <= radius * radius) & (t_cap < best)
            best = np.where(ok, t_cap, best)
            normal = np.where(ok[:, None], np.array([0.0, 0.0, nz]), normal)
    return best, normal


# ----------------------------------------------------------------------------- scene

_SPHERE_C, _SPHERE_R = np.array([0.05, 0.1, 0.05]), 0.6
_BOX_LO, _BOX_HI = np.array([0.25, -0.95, -0.8]), np.array([0.85, -0.35, -0.1])
_CYL_C, _CYL_R, _CYL_H = np.array([-0.6, 0.45, -0.35]), 0.25, 0.45
_BASE_LO, _BASE_HI = np.array([-0.95, -0.95, -1.0]), np.array([0.95, 0.95, -0.8])


def _intersect(o, d):
    """First hit over all objects: t (R,), normals (R, 3), object id (R,) (-1: miss)."""
    hits = [
        _sphere(o, d, _SPHERE_C, _SPHERE_R),
        _box(o, d, _BOX_LO, _BOX_HI),
        _cylinder(o, d, _CYL_C, _CYL_R, _CYL_H),
        _box(o, d, _BASE_LO, _BASE_HI),
    ]
    ts = np.stack([h[0] for h in hits], axis=1)  # (R, 4)
    obj = ts.argmin(axis=1)
    t = ts[np.arange(len(o)), obj]
    normals = np.stack([h[1] for h in hits], axis=1)[np.arange(len(o)), obj]
    obj = np.where(np.isfinite(t), obj, -1)
    return t, normals, obj


def _albedo(p, obj):
    """Textures: checker sphere, diagonal-striped box, ringed cylinder, checker base."""
    out = np.zeros_like(p)
    # sphere: 12 x 6 checker in longitude / latitude
    q = p - _SPHERE_C
    lon = np.arctan2(q[:, 1], q[:, 0]) / (2 * math.pi) + 0.5
    lat = np.arccos(np.clip(q[:, 2] / _SPHERE_R, -1, 1)) / math.pi
    chk = (np.floor(lon * 12) + np.floor(lat * 6)) % 2
    sph = np.where(chk[:, None] > 0, [0.85, 0.2, 0.15], [0.95, 0.9, 0.75])
    # box: diagonal stripes
    stripe = np.floor((p[:, 0] + p[:, 1] + p[:, 2]) * 6) % 2
    box = np.where(stripe[:, None] > 0, [0.15, 0.35, 0.8], [0.7, 0.85, 1.0])
    # cylinder: rings
    ring = np.floor((p[:, 2] - _CYL_C[2]) * 9) % 2
    cyl = np.where(ring[:, None] > 0, [0.2, 0.65, 0.25], [0.95, 0.85, 0.2])
    # base: checker in xy
    chk2 = (np.floor(p[:, 0] / 0.3) + np.floor(p[:, 1] / 0.3)) % 2
    base = np.where(chk2[:, None] > 0, [0.55, 0.55, 0.55], [0.25, 0.25, 0.3])
    for i, tex in enumerate((sph, box, cyl, base)):
        out = np.where((obj == i)[:, None], tex, out)
    return out


def _shade(o, d, environment: bool = False):
    """RGBA (R, 4) straight alpha and depth (R,) (inf: miss) of rays with unit directions;
    ``environment``: rays that miss the object hit the room (opaque, finite depth)."""
    t, n, obj = _intersect(o, d)
    hit = obj >= 0
    rgba = np.zeros((len(o), 4))
    depth = np.where(hit, t, np.inf)
    if environment and not hit.all():
        t_room, rgb_room = room_hit(o[~hit], d[~hit])
        rgba[~hit, :3], rgba[~hit, 3] = rgb_room, 1.0
        depth[~hit] = t_room
    if not hit.any():
        return rgba, depth
    oh, dh, nh, objh = o[hit], d[hit], n[hit], obj[hit]
    p = oh + t[hit][:, None] * dh
    nh = np.where((np.einsum("ij,ij->i", nh, dh) > 0)[:, None], -nh, nh)  # face the viewer
    light = np.broadcast_to(_LIGHT, p.shape)
    t_shadow, _, _ = _intersect(p + 1e-3 * nh, light)
    lit = ~np.isfinite(t_shadow)
    ndl = np.clip(nh @ _LIGHT, 0.0, 1.0) * lit
    albedo = _albedo(p, objh)
    h = _LIGHT[None] - dh
    h /= np.linalg.norm(h, axis=1, keepdims=True)
    ks = np.where(objh == 0, 0.6, np.where(objh == 3, 0.05, 0.25))
    spec = ks * np.clip(np.einsum("ij,ij->i", nh, h), 0.0, 1.0) ** _SHININESS * lit
    rgb = albedo * (_AMBIENT + (1 - _AMBIENT) * ndl)[:, None] + spec[:, None]
    rgba[hit, :3] = np.clip(rgb, 0.0, 1.0)
    rgba[hit, 3] = 1.0
    return rgba, depth


def ray_trace_view(c2w: torch.Tensor, resolution: int, fov_x: float = CAMERA_ANGLE_X,
                   environment: bool = False) -> tuple[np.ndarray, np.ndarray]:
    """Ray-traces one view of the procedural scene (the ground truth, not a NeRF render): RGBA float32 (H, W, 4) straight alpha and depth float32 (H, W), 0 = miss.

    ``environment``: inside the textured room (alpha 1 everywhere)."""
    s = SUPERSAMPLE
    res = resolution * s
    f = focal_from_fov(res, fov_x)
    # Pixel-centre rays as in cameras.generate_rays, in numpy (tiny torch ops are slow on busy CPUs).
    m = c2w.double().numpy()
    jj, ii = np.meshgrid(np.arange(res) + 0.5, np.arange(res) + 0.5)  # columns, rows
    dirs_cam = np.stack([(jj - res / 2) / f, -(ii - res / 2) / f, -np.ones_like(jj)], -1).reshape(-1, 3)
    d = dirs_cam @ m[:3, :3].T
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    o = np.broadcast_to(m[:3, 3], d.shape)
    rgba, depth = _shade(o, d, environment)
    rgba = downscale_area(rgba.reshape(res, res, 4).astype(np.float32), s)
    covered = np.isfinite(depth).reshape(resolution, s, resolution, s)
    dsum = np.where(np.isfinite(depth), depth, 0.0).reshape(resolution, s, resolution, s).sum(axis=(1, 3))
    cnt = covered.sum(axis=(1, 3))
    depth_px = np.where(cnt > 0, dsum / np.maximum(cnt, 1), 0.0).astype(np.float32)
    return rgba, depth_px


def _camera_poses(n: int, rng: np.random.Generator) -> list[torch.Tensor]:
    poses = []
    for _ in range(n):
        az = rng.uniform(0.0, 2 * math.pi)
        el = math.radians(rng.uniform(10.0, 75.0))
        eye = CAMERA_RADIUS * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        poses.append(look_at(eye.tolist(), (0.0, 0.0, 0.0)))
    return poses


def _spiral_poses(n: int, rng: np.random.Generator) -> list[torch.Tensor]:
    """``n`` cameras on a spiral over the same band as :func:`_camera_poses` (radius 4, elevation 10 to
    75 degrees, looking at the origin), the path a person walks around an object while filming it:
    ``round(sqrt(n / 4))`` turns (at least one) rising evenly, from a seeded azimuth."""
    turns = max(1, round(math.sqrt(n / 4)))
    az0 = rng.uniform(0.0, 2 * math.pi)
    poses = []
    for i in range(n):
        frac = (i + 0.5) / n
        az = az0 + 2 * math.pi * turns * frac
        el = math.radians(10.0 + 65.0 * frac)
        eye = CAMERA_RADIUS * np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])
        poses.append(look_at(eye.tolist(), (0.0, 0.0, 0.0)))
    return poses


def make_scene(
    output: str | Path,
    n_train: int = 60,
    n_val: int = 5,
    n_test: int = 10,
    resolution: int = 64,
    seed: int = 0,
) -> Path:
    """Renders the procedural scene into ``output`` in the Blender format; returns the folder.

    ``resolution`` is the image width and height in pixels. Views for train, val and test
    are drawn in that order from one generator seeded with ``seed`` (different poses per
    split). See the module docstring for the files written and the depth-map format.
    The CLI's ``--views N`` maps to ``n_train=N`` (val and test keep their defaults),
    ``--resolution`` to ``resolution`` and ``--seed`` to ``seed``.
    """
    out = Path(output)
    out.mkdir(parents=True, exist_ok=True)
    rng = np.random.default_rng(seed)
    for split, n in (("train", n_train), ("val", n_val), ("test", n_test)):
        (out / split).mkdir(exist_ok=True)
        frames = []
        for i, c2w in enumerate(_camera_poses(n, rng)):
            rgba, depth = ray_trace_view(c2w, resolution)
            write_png(out / split / f"r_{i}.png", np.round(rgba * 255).astype(np.uint8))
            d16 = np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16)
            write_png(out / split / f"r_{i}_depth.png", d16)
            frames.append({
                "file_path": f"./{split}/r_{i}",
                "depth_file_path": f"./{split}/r_{i}_depth.png",
                "rotation": 0.0,
                "transform_matrix": c2w.tolist(),
            })
        meta = {
            "camera_angle_x": CAMERA_ANGLE_X,
            "depth_scale": DEPTH_SCALE,
            "depth_note": "depth_file_path: 16-bit PNG, distance along the unit ray = value / depth_scale; 0 = background",
            "generator": f"ppo_nerf.data.scene_generator seed={seed} resolution={resolution}",
            "frames": frames,
        }
        (out / f"transforms_{split}.json").write_text(json.dumps(meta, indent=2))
    return out


def make_environment_scene(output: str | Path, n_views: int = 40, resolution: int = 192, seed: int = 0,
                           fov_x: float = ENVIRONMENT_FOV_X) -> Path:
    """Renders the object inside the textured room into ``output`` in the instant-ngp format; returns
    the folder. ``n_views`` frames in one ``transforms.json`` (every 8th is a test view), each
    ``resolution`` pixels square with a horizontal field of view ``fov_x`` (radians), on a spiral
    around the object (:func:`_spiral_poses`, its start drawn from ``seed``). See the module
    docstring for the files. The CLI's ``make-scene --environment --views N`` maps to ``n_views=N``.
    """
    out = Path(output)
    (out / "images").mkdir(parents=True, exist_ok=True)
    (out / "depth").mkdir(exist_ok=True)
    rng = np.random.default_rng(seed)
    frames = []
    for i, c2w in enumerate(_spiral_poses(n_views, rng)):
        rgba, depth = ray_trace_view(c2w, resolution, fov_x, environment=True)
        write_png(out / "images" / f"r_{i}.png", np.round(rgba[..., :3] * 255).astype(np.uint8))
        write_png(out / "depth" / f"r_{i}.png", np.clip(np.round(depth * DEPTH_SCALE), 0, 65535).astype(np.uint16))
        frames.append({"file_path": f"images/r_{i}.png", "depth_file_path": f"depth/r_{i}.png",
                       "transform_matrix": c2w.tolist()})
    f = focal_from_fov(resolution, fov_x)
    meta = {
        "fl_x": f, "fl_y": f, "cx": resolution / 2, "cy": resolution / 2, "w": resolution, "h": resolution,
        "aabb_scale": ROOM_AABB_SCALE,
        "depth_scale": DEPTH_SCALE,
        "depth_note": "depth_file_path: 16-bit PNG, distance along the unit ray = value / depth_scale",
        "generator": f"ppo_nerf.data.scene_generator environment seed={seed} resolution={resolution}",
        "frames": frames,
    }
    (out / "transforms.json").write_text(json.dumps(meta, indent=2))
    return out
