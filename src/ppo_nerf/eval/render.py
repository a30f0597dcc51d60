"""Rendering a trained run: whole camera views in chunks of rays, one image from a given camera,
or an orbit video (`ppo-nerf render`, .mp4 through imageio-ffmpeg)."""

from __future__ import annotations

import math
import time
from pathlib import Path
from typing import Optional

import numpy as np
import torch
from tqdm.auto import tqdm

from ppo_nerf.data.cameras import Cameras, c2w_problem, camera_rays, focal_from_fov, orbit_cameras
from ppo_nerf.data.images import to_uint8, write_png
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.memory import synchronize
from ppo_nerf.eval.scene_info import read_scene_info
from ppo_nerf.models import Model
from ppo_nerf.pipeline import load_run, resolve_device
from ppo_nerf.sizes import AUTO, Size
from ppo_nerf.space import SceneSpace

VIDEO_SUFFIXES = {".mp4", ".mov", ".mkv", ".webm", ".gif"}
IMAGE_SUFFIXES = {".png", ".jpg", ".jpeg"}


@torch.no_grad()
def render_view(model: Model, cameras: Cameras, index: int, space: SceneSpace, background: torch.Tensor,
                chunk: int = 4096) -> dict[str, torch.Tensor]:
    """One camera's image: rgb (H, W, 3), depth (H, W), opacity (H, W), samples_per_ray (H, W), all on CPU."""
    device = next(model.parameters()).device
    origins, directions = camera_rays(cameras, index)
    origins, directions = origins.to(device), directions.to(device)
    bg = background.to(device)
    parts: dict[str, list] = {"rgb": [], "depth": [], "opacity": [], "samples_per_ray": []}
    for i in range(0, origins.shape[0], chunk):
        rays = space.ray_bundle(origins[i:i + chunk], directions[i:i + chunk])
        out = model.render_rays(rays, bg)
        for k in parts:
            parts[k].append(out[k].float().cpu())
    w, h = cameras.size(index)
    return {"rgb": torch.cat(parts["rgb"]).view(h, w, 3).clamp(0, 1), "depth": torch.cat(parts["depth"]).view(h, w),
            "opacity": torch.cat(parts["opacity"]).view(h, w),
            "samples_per_ray": torch.cat(parts["samples_per_ray"]).view(h, w)}


def timed_render_view(model: Model, cameras: Cameras, index: int, space: SceneSpace, background: torch.Tensor,
                      chunk: int, device: torch.device) -> tuple[dict[str, torch.Tensor], float]:
    """``render_view`` and its seconds, the device synchronised on both sides (what eval and the
    sampler comparison report as render time per image)."""
    synchronize(device)
    t = time.perf_counter()
    out = render_view(model, cameras, index, space, background, chunk=chunk)
    synchronize(device)
    return out, time.perf_counter() - t


def parse_c2w(text: str) -> torch.Tensor:
    """16 numbers, row-major, separated by spaces or commas -> (4, 4)."""
    try:
        values = [float(v) for v in text.replace(",", " ").split()]
    except ValueError:
        raise PPONeRFError(f"--c2w: expected 16 numbers, got {text!r}") from None
    if len(values) != 16 or not all(math.isfinite(v) for v in values):
        raise PPONeRFError(f"--c2w: expected 16 finite numbers (row-major 4x4), got {len(values)}")
    problem = c2w_problem(np.array(values).reshape(4, 4))  # beyond float32 ("1e39"), or a singular rotation
    if problem:
        raise PPONeRFError(f"--c2w: the matrix {problem}")
    return torch.tensor(values, dtype=torch.float32).view(4, 4)


def single_camera(c2w: torch.Tensor, width: int, height: int, fov_x: float) -> Cameras:
    """A pinhole camera at ``c2w`` (4, 4) with square pixels and the principal point at the centre."""
    f = focal_from_fov(width, fov_x)
    one = lambda v: torch.tensor([v], dtype=torch.float32)  # noqa: E731
    return Cameras(c2w=c2w[None], fx=one(f), fy=one(f), cx=one(width / 2), cy=one(height / 2), width=width, height=height)


def render(run_dir: Path, output: Path, device: str = "auto", c2w: Optional[str] = None,
           width: Optional[int] = None, height: Optional[int] = None, fov_x: Optional[float] = None,
           n_frames: int = 60, fps: int = 24, quiet: bool = False, render_chunk: Size = AUTO) -> Path:
    """`ppo-nerf render`: an image (.png/.jpg, the first training camera or ``c2w``) or an orbit video
    (``render_chunk``: rays per chunk, a number, else the run's own, "auto" being the device's)."""
    output = Path(output)
    suffix = output.suffix.lower()
    if suffix not in VIDEO_SUFFIXES | IMAGE_SUFFIXES:
        raise PPONeRFError(f"{output}: unknown output type {suffix!r}; use .mp4 for a video or .png for an image")
    dev = resolve_device(device)
    cfg, model, step, _ = load_run(Path(run_dir), dev, render_chunk=render_chunk)
    info = read_scene_info(Path(run_dir))
    w = width or info["width"]
    h = height or info["height"]
    fov = fov_x if fov_x is not None else info["fov_x"]
    if w <= 0 or h <= 0 or not (0 < fov < math.pi):
        raise PPONeRFError(f"bad camera: {w}x{h} pixels, fov_x {fov} rad")
    background = torch.tensor(cfg.background, dtype=torch.float32)
    space = model.space
    output.parent.mkdir(parents=True, exist_ok=True)

    if suffix in IMAGE_SUFFIXES:
        cam_c2w = parse_c2w(c2w) if c2w else torch.tensor(info["first_c2w"], dtype=torch.float32)
        cams = single_camera(cam_c2w, w, h, fov)
        out = render_view(model, cams, 0, space, background, chunk=cfg.train.render_chunk)
        write_png(output, to_uint8(out["rgb"]))
        if not quiet:
            print(f"rendered {w}x{h} at {float(out['samples_per_ray'].float().mean()):.1f} samples/ray -> {output}")
        return output

    if c2w:
        raise PPONeRFError("--c2w renders a single image: give an output ending in .png")
    import imageio.v2 as imageio

    centre = 0.5 * (torch.tensor(info["aabb"][0]) + torch.tensor(info["aabb"][1]))
    cams = orbit_cameras(n_frames, info["camera_distance"], max(info["elevation_deg"], 15.0), w, h, fov,
                         center=tuple(centre.tolist()))
    writer = imageio.get_writer(str(output), fps=fps, **({"codec": "libx264", "quality": 8,
                                                          "macro_block_size": 1} if suffix != ".gif" else {}))
    try:
        for i in tqdm(range(n_frames), disable=quiet, desc="render"):
            out = render_view(model, cams, i, space, background, chunk=cfg.train.render_chunk)
            writer.append_data(to_uint8(out["rgb"]))
    finally:
        writer.close()
    if not quiet:
        print(f"rendered {n_frames} frames of {w}x{h} -> {output}")
    return output
