"""What a run remembers about its scene besides weights: image size, intrinsics, camera orbit.

Written to ``RUN/scene.json`` at training time so rendering and export need not reopen the dataset.
"""

from __future__ import annotations

import json
import math
from pathlib import Path

import torch

from ppo_nerf.data.dataset import SceneDataset
from ppo_nerf.errors import CheckpointError
from ppo_nerf.files import write_json


def scene_info(data: SceneDataset) -> dict:
    cams = data.cameras
    pos = cams.c2w[:, :3, 3] - data.centre  # (N, 3)
    dist = pos.norm(dim=-1)
    elevation = torch.rad2deg(torch.asin((pos[:, 2] / dist.clamp_min(1e-9)).clamp(-1, 1)))
    # The default camera (render, the web viewer) is the first training view, with its own size: the
    # median focal length over the views of that size, so a portrait view never gets a landscape one's.
    same = (cams.widths == cams.width) & (cams.heights == cams.height)
    focal = float(cams.fx[same.to(cams.fx.device)].median())
    return {
        "width": cams.width,
        "height": cams.height,
        "focal": focal,
        "fov_x": 2.0 * math.atan(0.5 * cams.width / focal),
        "camera_distance": data.camera_distance,
        "elevation_deg": float(elevation.median()),
        "aabb": data.aabb.tolist(),
        "first_c2w": cams.c2w[0].tolist(),
        # Where the training views were taken from: the baked export colours each voxel as seen from them.
        "camera_centres": [[round(float(v), 6) for v in c] for c in cams.c2w[:, :3, 3]],
    }


def write_scene_info(run_dir: Path, data: SceneDataset) -> None:
    write_json(Path(run_dir) / "scene.json", scene_info(data))


def read_scene_info(run_dir: Path) -> dict:
    path = Path(run_dir) / "scene.json"
    try:
        return json.loads(path.read_text())
    except FileNotFoundError:
        raise CheckpointError(f"{path}: missing (the run was not made by `ppo-nerf train`?)") from None
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
