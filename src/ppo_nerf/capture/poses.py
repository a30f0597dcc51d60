"""From COLMAP's poses to the project's world: convention, centre, orientation, scale, scene box.

Plain numpy, no pycolmap. COLMAP gives world-to-camera poses in the OpenCV camera convention (+x
right, +y down, looking down +z) in a world of arbitrary origin, orientation and scale. The
dataset loaders want camera-to-world matrices in the OpenGL convention (+y up, looking down -z)
in a world laid out like Blender's (:mod:`ppo_nerf.data.instant_ngp`):

1. invert and flip the camera's y and z axes (:func:`opencv_to_opengl`);
2. centre: the point the cameras look at, the least-squares closest point to every optical axis
   (:func:`look_at_point`), goes to the origin;
3. orient: the mean of the cameras' up vectors goes to +z (:func:`rotation_to_z`), so that
   orbits (``render``, the viewer) circle the scene as in Blender (where the up vectors cancel
   out, COLMAP's axes stay);
4. scale: the mean distance of the cameras from the centre becomes ``CAMERA_RADIUS`` = 4, the
   radius of ``make-scene``'s cameras and of instant-ngp's ``colmap2nerf`` ("NeRF sized"), so the
   object of an orbit capture sits about where the Blender box [-1.5, 1.5]^3 expects it;
5. ``aabb_scale`` from the cameras' spread (:func:`choose_aabb_scale`).

Also :func:`umeyama` (the similarity that best maps one point set onto another) and
:func:`rotation_error_deg`, with which tests compare recovered poses with known ones.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

CAMERA_RADIUS = 4.0
"""Mean distance of the cameras from the scene centre after :func:`normalize_poses` (world units)."""
MAX_AABB_SCALE = 128
"""instant-ngp's largest ``aabb_scale``."""
_AABB_MARGIN = 1.25  # the box's half-size over the farthest camera's distance, at least
_PARALLEL = 1e-3  # smallest eigenvalue of the mean (I - d d^T) below which the optical axes count as parallel


def opencv_to_opengl(c2w: np.ndarray) -> np.ndarray:
    """Camera-to-world (..., 4, 4) with the camera's y and z axes flipped: OpenCV <-> OpenGL (its own inverse)."""
    out = np.array(c2w, dtype=np.float64, copy=True)
    out[..., :3, 1:3] *= -1.0
    return out


def world_to_camera_to_c2w(w2c: np.ndarray) -> np.ndarray:
    """Inverts rigid world-to-camera matrices (..., 3 or 4, 4) -> camera-to-world (..., 4, 4)."""
    w2c = np.asarray(w2c, dtype=np.float64)
    r, t = w2c[..., :3, :3], w2c[..., :3, 3]
    rt = np.swapaxes(r, -1, -2)
    out = np.zeros(w2c.shape[:-2] + (4, 4))
    out[..., :3, :3] = rt
    out[..., :3, 3] = -(rt @ t[..., None])[..., 0]
    out[..., 3, 3] = 1.0
    return out


def look_at_point(c2w: np.ndarray) -> np.ndarray:
    """The least-squares closest point (3,) to the optical axes of OpenGL cameras (N, 4, 4).

    Minimises sum_i |(I - d_i d_i^T)(p - o_i)|^2 over p (d_i the unit viewing direction -z, o_i the
    centre): the point an orbit capture looks at. Where the axes are (nearly) parallel, a
    forward-facing capture, that point is undetermined along them and the cameras' centroid is
    returned instead.
    """
    c2w = np.asarray(c2w, dtype=np.float64)
    o = c2w[:, :3, 3]
    d = -c2w[:, :3, 2]
    d = d / np.linalg.norm(d, axis=1, keepdims=True)
    proj = np.eye(3)[None] - d[:, :, None] * d[:, None, :]  # (N, 3, 3)
    a = proj.sum(axis=0)
    b = (proj @ o[:, :, None]).sum(axis=0)[:, 0]
    if len(c2w) < 2 or np.linalg.eigvalsh(a / len(c2w))[0] < _PARALLEL:
        return o.mean(axis=0)
    return np.linalg.solve(a, b)


def rotation_to_z(up: np.ndarray) -> np.ndarray:
    """The rotation (3, 3) taking the direction ``up`` (3,) to +z by the shortest arc (Rodrigues)."""
    u = np.asarray(up, dtype=np.float64)
    u = u / np.linalg.norm(u)
    z = np.array([0.0, 0.0, 1.0])
    v, c = np.cross(u, z), float(u @ z)
    if c < -1.0 + 1e-12:  # up is -z: half a turn about x
        return np.diag([1.0, -1.0, -1.0])
    k = np.array([[0.0, -v[2], v[1]], [v[2], 0.0, -v[0]], [-v[1], v[0], 0.0]])
    return np.eye(3) + k + k @ k / (1.0 + c)


def choose_aabb_scale(positions: np.ndarray) -> int:
    """``aabb_scale`` for cameras at ``positions`` (N, 3) in the normalised world (centre at 0).

    The loader's box is [-1.5 s, 1.5 s]^3 for ``aabb_scale`` s. It must hold every camera and some
    of what the cameras see around the object beyond them (a camera looks across the centre at the
    surroundings behind it): the box reaches a quarter beyond the farthest camera,
    1.5 s >= 1.25 max r. A power of two, as instant-ngp requires (its density grid's cascades
    each double the box), from 1 to 128 (instant-ngp's largest). An orbit at ``CAMERA_RADIUS`` 4
    gives 4 (the box [-6, 6]^3, which holds ``make-scene --environment``'s room) while no camera is
    farther out than 4.8; one camera twice as far out gives 8.
    """
    r = float(np.linalg.norm(np.asarray(positions, dtype=np.float64), axis=1).max(initial=0.0))
    need = _AABB_MARGIN * r / 1.5
    s = 1
    while s < need and s < MAX_AABB_SCALE:
        s *= 2
    return s


@dataclass
class Normalization:
    """The similarity that took COLMAP's world to the dataset's:
    ``x_world = scale * rotation @ (x_colmap - centre)``."""

    centre: np.ndarray  # (3,) in COLMAP's world
    rotation: np.ndarray  # (3, 3)
    scale: float
    aabb_scale: int

    def matrix(self) -> np.ndarray:
        """The similarity as a 4x4 matrix acting on homogeneous points of COLMAP's world."""
        m = np.eye(4)
        m[:3, :3] = self.scale * self.rotation
        m[:3, 3] = -self.scale * self.rotation @ self.centre
        return m


def normalize_poses(w2c_opencv: np.ndarray) -> tuple[np.ndarray, Normalization]:
    """COLMAP's world-to-camera poses (N, 3 or 4, 4), OpenCV convention -> camera-to-world (N, 4, 4)
    in the OpenGL convention, centred, +z up and scaled (steps 1-5 of the module docstring)."""
    c2w = opencv_to_opengl(world_to_camera_to_c2w(w2c_opencv))
    centre = look_at_point(c2w)
    up = c2w[:, :3, 1].mean(axis=0)
    rot = rotation_to_z(up) if np.linalg.norm(up) > 1e-6 else np.eye(3)  # up vectors that cancel: COLMAP's axes
    mean_dist = float(np.linalg.norm(c2w[:, :3, 3] - centre, axis=1).mean())
    scale = CAMERA_RADIUS / mean_dist if mean_dist > 0 else 1.0
    out = c2w.copy()
    out[:, :3, :3] = rot @ c2w[:, :3, :3]
    out[:, :3, 3] = scale * (c2w[:, :3, 3] - centre) @ rot.T
    norm = Normalization(centre=centre, rotation=rot, scale=scale, aabb_scale=choose_aabb_scale(out[:, :3, 3]))
    return out, norm


def umeyama(src: np.ndarray, dst: np.ndarray, with_scale: bool = True) -> tuple[float, np.ndarray, np.ndarray]:
    """The similarity ``dst ~ s * R @ src + t`` minimising the squared error over point pairs (N, 3)
    (Umeyama 1991): returns ``(s, R, t)``, R a proper rotation (det +1). ``with_scale`` False: s = 1."""
    src, dst = np.asarray(src, dtype=np.float64), np.asarray(dst, dtype=np.float64)
    mu_s, mu_d = src.mean(axis=0), dst.mean(axis=0)
    xs, xd = src - mu_s, dst - mu_d
    cov = xd.T @ xs / len(src)
    u, sig, vt = np.linalg.svd(cov)
    e = np.eye(3)
    if np.linalg.det(u) * np.linalg.det(vt) < 0:
        e[2, 2] = -1.0
    r = u @ e @ vt
    var_s = float((xs ** 2).sum() / len(src))
    s = float(np.trace(np.diag(sig) @ e) / var_s) if with_scale and var_s > 0 else 1.0
    t = mu_d - s * r @ mu_s
    return s, r, t


def rotation_error_deg(r_a: np.ndarray, r_b: np.ndarray) -> np.ndarray:
    """Angle in degrees of ``r_a^T r_b`` for rotations (..., 3, 3): how far apart two orientations are."""
    rel = np.swapaxes(np.asarray(r_a), -1, -2) @ np.asarray(r_b)
    cos = (np.trace(rel, axis1=-2, axis2=-1) - 1.0) / 2.0
    return np.degrees(np.arccos(np.clip(cos, -1.0, 1.0)))
