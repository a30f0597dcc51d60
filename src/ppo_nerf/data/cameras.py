"""Pinhole cameras (optionally with OpenCV radial-tangential distortion) and ray generation.

Conventions (Blender / NeRF / nerfstudio): camera-to-world matrices in the OpenGL frame,
+x right, +y up, the camera looks down -z. Pixel ``(x, y)`` is column x, row y counted from
the top-left; rays go through pixel centres ``(x + 0.5, y + 0.5)``. Intrinsics and the
distortion model use the image convention (v grows downwards), as OpenCV and instant-ngp do;
the y flip to OpenGL happens after undistortion.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, replace

import numpy as np
import torch

FLOAT32_MAX = float(np.finfo(np.float32).max)


@dataclass
class Cameras:
    """A batch of N pinhole cameras, each with its own intrinsics and image size.

    ``width`` / ``height`` are the first camera's size, every camera's where :attr:`uniform`; the
    per-camera sizes are ``widths`` / ``heights`` (filled from ``width`` / ``height`` where not given,
    so a set of one size is the case of equal rows). A phone held two ways gives two sizes.
    """

    c2w: torch.Tensor  # (N, 4, 4) float32, camera-to-world, OpenGL convention
    fx: torch.Tensor  # (N,) float32, pixels
    fy: torch.Tensor  # (N,)
    cx: torch.Tensor  # (N,)
    cy: torch.Tensor  # (N,)
    width: int
    height: int
    distortion: torch.Tensor | None = None  # (N, 4) k1 k2 p1 p2, None where undistorted
    widths: torch.Tensor | None = None  # (N,) int64 on the CPU (sizes are bookkeeping, not maths)
    heights: torch.Tensor | None = None  # (N,) int64

    def __post_init__(self):
        n = len(self)
        if self.widths is None:
            self.widths = torch.full((n,), int(self.width), dtype=torch.long)
        if self.heights is None:
            self.heights = torch.full((n,), int(self.height), dtype=torch.long)
        self.widths = torch.as_tensor(self.widths, dtype=torch.long).cpu().reshape(n)
        self.heights = torch.as_tensor(self.heights, dtype=torch.long).cpu().reshape(n)
        if n:
            self.width, self.height = int(self.widths[0]), int(self.heights[0])

    def __len__(self) -> int:
        return int(self.c2w.shape[0])

    @property
    def uniform(self) -> bool:
        """True where every camera has one image size."""
        return bool((self.widths == self.width).all() and (self.heights == self.height).all())

    def size(self, index: int) -> tuple[int, int]:
        """(width, height) of camera ``index``."""
        return int(self.widths[index]), int(self.heights[index])

    def to(self, device) -> "Cameras":
        return replace(
            self,
            c2w=self.c2w.to(device),
            fx=self.fx.to(device),
            fy=self.fy.to(device),
            cx=self.cx.to(device),
            cy=self.cy.to(device),
            distortion=None if self.distortion is None else self.distortion.to(device),
        )

    def __getitem__(self, index) -> "Cameras":
        """A subset of the cameras (int, slice, list or tensor of indices)."""
        if isinstance(index, int):
            index = [index]
        on_cpu = index.cpu() if torch.is_tensor(index) else index  # the sizes stay on the CPU
        return replace(
            self,
            c2w=self.c2w[index],
            fx=self.fx[index],
            fy=self.fy[index],
            cx=self.cx[index],
            cy=self.cy[index],
            distortion=None if self.distortion is None else self.distortion[index],
            widths=self.widths[on_cpu],
            heights=self.heights[on_cpu],
        )

    def downscaled(self, factor: int) -> "Cameras":
        """Intrinsics for images downscaled by ``factor`` (sizes floored, bottom/right cropped)."""
        if factor == 1:
            return self
        return replace(
            self,
            fx=self.fx / factor,
            fy=self.fy / factor,
            cx=self.cx / factor,
            cy=self.cy / factor,
            width=self.width // factor,
            height=self.height // factor,
            widths=self.widths // factor,
            heights=self.heights // factor,
        )


def c2w_problem(c2w: np.ndarray) -> str | None:
    """Why a (4, 4) float64 camera-to-world matrix cannot be a camera, or None where it can.

    Values must be finite as float32 (the cameras' dtype: 1e39 passes a float64 check and becomes
    inf), and the rotation block must have full rank: a singular one maps pixels to zero or parallel
    ray directions, and their normalisation gives NaN rays rather than an error.
    """
    if not (np.abs(c2w) <= FLOAT32_MAX).all():  # NaN fails the comparison too
        return "has non-finite values (or values beyond float32's range)"
    if np.linalg.matrix_rank(c2w[:3, :3]) < 3:
        return "has a singular rotation (upper-left 3x3)"
    return None


def focal_from_fov(width: int, fov_x: float) -> float:
    """Focal length in pixels from a horizontal field of view in radians."""
    return 0.5 * width / math.tan(0.5 * fov_x)


# ----------------------------------------------------------------------------- distortion


def distort(xy: torch.Tensor, dist: torch.Tensor) -> torch.Tensor:
    """OpenCV radial-tangential model on normalised image points.

    xy: (R, 2) undistorted normalised coordinates (y down); dist: (R, 4) k1 k2 p1 p2.
    Returns the distorted normalised coordinates (R, 2).
    """
    x, y = xy[:, 0], xy[:, 1]
    k1, k2, p1, p2 = dist.unbind(-1)
    r2 = x * x + y * y
    radial = 1.0 + r2 * (k1 + r2 * k2)
    xd = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x)
    yd = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y
    return torch.stack([xd, yd], dim=-1)


def undistort(xy_d: torch.Tensor, dist: torch.Tensor, iterations: int = 10) -> torch.Tensor:
    """Inverts :func:`distort` with Newton's method (analytic 2x2 Jacobian), as nerfstudio does.

    xy_d: (R, 2) distorted normalised points; dist: (R, 4). Returns undistorted points (R, 2).
    """
    xd, yd = xy_d[:, 0], xy_d[:, 1]
    k1, k2, p1, p2 = dist.unbind(-1)
    x, y = xd.clone(), yd.clone()
    for _ in range(iterations):
        r2 = x * x + y * y
        radial = 1.0 + r2 * (k1 + r2 * k2)
        d_radial = k1 + 2.0 * k2 * r2  # d radial / d r2
        fx = x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x) - xd
        fy = y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y - yd
        fx_x = radial + 2.0 * x * x * d_radial + 2.0 * p1 * y + 6.0 * p2 * x
        fx_y = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        fy_x = 2.0 * x * y * d_radial + 2.0 * p1 * x + 2.0 * p2 * y
        fy_y = radial + 2.0 * y * y * d_radial + 6.0 * p1 * y + 2.0 * p2 * x
        det = fx_x * fy_y - fx_y * fy_x
        ok = det.abs() > 1e-12
        det = torch.where(ok, det, torch.ones_like(det))
        step_x = torch.where(ok, (fx * fy_y - fy * fx_y) / det, torch.zeros_like(det))
        step_y = torch.where(ok, (fy * fx_x - fx * fy_x) / det, torch.zeros_like(det))
        x = x - step_x
        y = y - step_y
    return torch.stack([x, y], dim=-1)


# ----------------------------------------------------------------------------- rays


def generate_rays(
    cameras: Cameras, cam_idx: torch.Tensor, px: torch.Tensor, py: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """World-space rays through pixel centres.

    cam_idx, px, py: (R,) integer camera indices, columns and rows.
    Returns origins (R, 3) and unit directions (R, 3), float32, on the cameras' device.
    Where ``cameras.distortion`` is set, pixel positions are undistorted first (Newton, 10 its).
    """
    device = cameras.c2w.device
    cam_idx = cam_idx.to(device=device, dtype=torch.long)
    u = px.to(device=device, dtype=torch.float32) + 0.5
    v = py.to(device=device, dtype=torch.float32) + 0.5
    x = (u - cameras.cx[cam_idx]) / cameras.fx[cam_idx]
    y = (v - cameras.cy[cam_idx]) / cameras.fy[cam_idx]  # image convention: y down
    if cameras.distortion is not None:
        dist = cameras.distortion[cam_idx].to(torch.float32)
        if bool((dist != 0).any()):
            xy = undistort(torch.stack([x, y], dim=-1), dist)
            x, y = xy[:, 0], xy[:, 1]
    dirs_cam = torch.stack([x, -y, -torch.ones_like(x)], dim=-1)  # (R, 3) OpenGL camera frame
    c2w = cameras.c2w[:, :3, :].to(torch.float32)  # (N, 3, 4)
    dirs = (c2w[cam_idx, :, :3] @ dirs_cam[:, :, None])[:, :, 0]  # (R, 3)
    dirs = dirs / dirs.norm(dim=-1, keepdim=True)
    origins = c2w[cam_idx, :, 3]  # (R, 3)
    return origins, dirs


def camera_rays(cameras: Cameras, index: int) -> tuple[torch.Tensor, torch.Tensor]:
    """All rays of camera ``index``, row-major: origins (H*W, 3), directions (H*W, 3)."""
    device = cameras.c2w.device
    w, h = cameras.size(index)
    ys, xs = torch.meshgrid(torch.arange(h, device=device), torch.arange(w, device=device), indexing="ij")
    idx = torch.full((h * w,), int(index), dtype=torch.long, device=device)
    return generate_rays(cameras, idx, xs.reshape(-1), ys.reshape(-1))


# ----------------------------------------------------------------------------- poses


def look_at(eye, target, up=(0.0, 0.0, 1.0)) -> torch.Tensor:
    """Camera-to-world (4, 4) float32 for a camera at ``eye`` looking at ``target`` (OpenGL)."""
    eye_t = torch.as_tensor(eye, dtype=torch.float32)
    target_t = torch.as_tensor(target, dtype=torch.float32)
    up_t = torch.as_tensor(up, dtype=torch.float32)
    z = eye_t - target_t  # camera looks down -z
    z = z / z.norm()
    x = torch.linalg.cross(up_t, z)
    if x.norm() < 1e-6:  # looking along `up`: pick any perpendicular right vector
        alt = torch.tensor([0.0, 1.0, 0.0]) if abs(float(z[1])) < 0.9 else torch.tensor([1.0, 0.0, 0.0])
        x = torch.linalg.cross(alt, z)
    x = x / x.norm()
    y = torch.linalg.cross(z, x)
    c2w = torch.eye(4, dtype=torch.float32)
    c2w[:3, 0], c2w[:3, 1], c2w[:3, 2], c2w[:3, 3] = x, y, z, eye_t
    return c2w


def orbit_cameras(
    n: int,
    radius: float,
    elevation_deg: float,
    width: int,
    height: int,
    fov_x: float,
    center=(0.0, 0.0, 0.0),
) -> Cameras:
    """``n`` cameras evenly spaced on a circle around ``center`` (+z up), looking at it."""
    c = torch.as_tensor(center, dtype=torch.float32)
    elev = math.radians(elevation_deg)
    poses = []
    for i in range(n):
        az = 2.0 * math.pi * i / n
        eye = c + radius * torch.tensor(
            [math.cos(elev) * math.cos(az), math.cos(elev) * math.sin(az), math.sin(elev)]
        )
        poses.append(look_at(eye, c))
    f = focal_from_fov(width, fov_x)
    ones = torch.ones(n, dtype=torch.float32)
    return Cameras(
        c2w=torch.stack(poses),
        fx=ones * f,
        fy=ones * f,
        cx=ones * (width / 2),
        cy=ones * (height / 2),
        width=width,
        height=height,
    )
