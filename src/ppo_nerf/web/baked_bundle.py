"""The baked bundle (``web/bake.py`` makes its grid): writing it, reading it back, and its PyTorch reference
renderer, the one the viewer's baked marching pass (``static/baked.js``) follows step for step.

The march, per ray (bounded scenes): the slab test against the grid's box (``field.box``: the occupied part of
the scene box) gives [near, far]; samples sit on the
lattice ``t_i = near + (i + 0.5) step``; each reads the voxel containing it (nearest, one texel fetch):

- occupied (a > 0): composite ``alpha[a]`` with the voxel's colour front to back, go to i + 1; the colour is
  its rgb / 255, plus ``k . d`` for the ray's unit direction d where the bundle has ``field.sheen`` (k read from
  the same voxel of that second texture, a second fetch), clamped to [0, 1];
- empty (a = 0, r = D): the voxels within D - 1 of it are all empty, so jump to the first lattice sample past
  the ray's exit from that box (at least i + 1).

It stops at ``far``, below the transmittance ``early_termination``, or after ``max_steps`` fetches. An unbounded
scene's march runs on the contracted lattice instead (``web/baked_render.py``'s ``march_unbounded``). Samples per
pixel counts the voxel fetches (empty ones included): that is what the texel budget pays for. The viewer packs
a voxel and its sheen into one RGBA16UI texel (8 bytes), so the sheen costs no fetch of its own.
"""

from __future__ import annotations

import hashlib
import json
import math
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ppo_nerf import __version__
from ppo_nerf.files import atomic_write_bytes
from ppo_nerf.models import NGPModel

from .bake import ALPHA, BAKED_KIND, SHEEN, THICKNESS, VOXELS, BakeConfig, bake, min_code, sheen_values, \
    step_length, voxel_size
from .bundle import BundleError, read_tensors
from .export import FORMAT, FORMAT_VERSION, ExportSummary, _camera_section, _check_output, _scene_section, _Writer, \
    copy_viewer


def baked_sections(model: NGPModel, cfg: BakeConfig, w: _Writer,
                   cameras: Optional[torch.Tensor] = None) -> tuple[dict, dict]:
    """The manifest's ``field`` and ``sampler`` sections of a baked bundle, its tensors added to ``w``."""
    grid = bake(model, cfg, cameras)
    unbounded = bool(model.space.unbounded)
    table = THICKNESS if unbounded else ALPHA
    w.add(VOXELS, grid.voxels)
    w.add(table, grid.alpha)
    if grid.sheen is not None:
        w.add(SHEEN, grid.sheen)
    r = cfg.resolution
    dims = list(grid.voxels.shape[:3])
    step = step_length(model, cfg)
    field = {"type": BAKED_KIND, "resolution": r, "dims": dims, "first": list(grid.first),
             "box": [list(grid.box[0]), list(grid.box[1])], "voxels": VOXELS,
             **({"thickness": THICKNESS} if unbounded else {"alpha": ALPHA}),
             "voxel_size": voxel_size(model, r), "directions": cfg.directions, "supersample": cfg.supersample,
             "min_code": min_code(model, cfg),
             "layout": "uint8 (nx, ny, nz, 4) = dims, flat index (i ny + j) nz + k, i along x, over box (the "
                       "occupied part of a resolution^3 lattice of the scene box, from its voxel first"
                       + ("; unbounded: of the grids' [0, 1]^3, the contracted space, and box in its units" if unbounded
                          else "") + "); a > 0: rgb colour, a = 255 (1 - exp(-sigma h)), h = voxel_size"
                       + (" times the contraction's stretch at the voxel centre (web/bake.py lattice_lengths)"
                          if unbounded else "") + "; a = 0: r = Chebyshev distance in voxels to an occupied one",
             "colour": ("rgb + k . d, k from sheen, " if grid.sheen is not None else "rgb, ")
                       + "fitted by least squares to the field's colours at the voxel centre seen from "
                       + ("the training cameras" if cameras is not None and len(cameras) else "a Fibonacci sphere")
                       + ", weighted by their cosine with the density gradient"}
    if grid.sheen is not None:
        field.update({"sheen": SHEEN, "sheen_scale": grid.sheen_scale,
                      "sheen_layout": "uint8 (nx, ny, nz, 4) as voxels; an occupied voxel's k = (byte - 128) / 127 "
                                      "sheen_scale in its first three bytes, the colour rgb / 255 + k . d, d the ray's "
                                      "unit direction, clamped to [0, 1]"})
    steps = unbounded_max_steps(step) if unbounded else max_steps(grid.box, step)
    sampler = {"kind": BAKED_KIND, "modes": [BAKED_KIND], "step": step, "max_steps": steps,
               "early_termination": cfg.early_termination, "n_bins": 255,
               "occupied_fraction": float((grid.voxels[..., 3] > 0).mean()),  # of the box's voxels
               "march": ("s_i = i step in the contracted layout's measure (scene.bins), the sample at the middle of "
                         "[t(s_i), t(s_i + step)]; occupied: composite 1 - exp(-thickness[a] dt / h); empty: skip "
                         "f (D - 1) voxels at the contracted point's speed, f the first of SKIP_TRIES whose landing "
                         "sample stays within D - 1 voxels, else one step" if unbounded else
                         "t_i = near + (i + 0.5) step; occupied: composite alpha[a]; empty: jump past the box of "
                         "voxels within D - 1") + " (web/baked_bundle.py)"}
    return field, sampler


def max_steps(box, step: float) -> int:
    """Fetches a ray may take: every lattice sample along the box's diagonal (an upper bound, for the loop)."""
    diagonal = math.dist(box[0], box[1])
    return int(math.ceil(diagonal / step)) + 2


def unbounded_max_steps(step: float) -> int:
    """Samples an unbounded ray may take: its span in the contracted layout is below 1 before the box, the box's
    diagonal (at most 2 sqrt 3 half-sizes) through it, and 1 after it."""
    return int(math.ceil((2.0 + 2.0 * math.sqrt(3.0)) / step)) + 2


def export_baked(model: NGPModel, info: dict, background, output: Path, step: int, source: dict,
                 cfg: BakeConfig) -> ExportSummary:
    """Write a baked bundle of ``model`` (manifest ``kind: "baked"``) with the viewer's files."""
    output = Path(output)
    _check_output(output)
    w = _Writer()
    cameras = info.get("camera_centres")
    field, sampler = baked_sections(model, cfg, w, None if cameras is None else torch.tensor(cameras, dtype=torch.float32))
    blob = w.blob()
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "kind": BAKED_KIND, "created_by": f"ppo-nerf {__version__}",
        "precision": "u8", "source": {**source, "step": int(step)}, "live": False,
        "scene": _scene_section(model, background), "camera": _camera_section(info, model.space.centre.tolist()),
        "field": field, "sampler": sampler, "tensors": w.tensors,
        "weights": {"file": "weights.bin", "bytes": len(blob), "sha256": hashlib.sha256(blob).hexdigest()},
    }
    output.mkdir(parents=True, exist_ok=True)
    copy_viewer(output)
    atomic_write_bytes(output / "weights.bin", blob)
    atomic_write_bytes(output / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
    import gzip
    total = sum(p.stat().st_size for p in output.iterdir() if p.is_file() and not p.name.startswith("."))
    return ExportSummary(bundle=str(output), total_bytes=total, weights_bytes=len(blob),
                         weights_gzip_bytes=len(gzip.compress(blob, 6)),
                         parts={name.split(".", 1)[1]: t["nbytes"] for name, t in w.tensors.items()},
                         modes=[BAKED_KIND], step=int(step), precision="u8")


class BakedScene:
    """A baked bundle in memory: what the reference renderer reads."""

    def __init__(self, manifest: dict, tensors: dict):
        f, s = manifest["field"], manifest["sampler"]
        dims = [int(n) for n in f["dims"]]
        self.unbounded = bool(manifest["scene"].get("unbounded", False))
        table = "thickness" if self.unbounded else "alpha"
        v = tensors.get(f.get("voxels"))
        a = tensors.get(f.get(table))
        if v is None or a is None or v.dtype != np.uint8 or list(v.shape) != [*dims, 4] or a.shape != (256,):
            raise BundleError(f"the baked tensors are not uint8 ({', '.join(map(str, dims))}, 4) voxels and a "
                              f"256-entry {table} table")
        self.sheen = None  # (N, 3) float32 k of each voxel, or None: a diffuse bundle
        if "sheen" in f:
            k = tensors.get(f["sheen"])
            if k is None or k.dtype != np.uint8 or list(k.shape) != [*dims, 4]:
                raise BundleError(f"the sheen tensor {f['sheen']} is not uint8 ({', '.join(map(str, dims))}, 4)")
            self.sheen = sheen_values(torch.from_numpy(k.reshape(-1, 4)[:, :3].astype(np.int64)), float(f["sheen_scale"]))
        self.dims = torch.tensor(dims, dtype=torch.int64)
        self.voxels = torch.from_numpy(v.reshape(-1, 4).astype(np.int64))
        self.alpha = torch.from_numpy(a.astype(np.float32))  # the code's opacity a step (unbounded: thickness)
        self.aabb = torch.tensor(f["box"], dtype=torch.float32)  # the grid's box: where the march runs
        if self.unbounded:  # the march runs through all of space; the box is in the lattice's grid units
            from ppo_nerf.space import SceneSpace

            self.space = SceneSpace(torch.tensor(manifest["scene"]["aabb"], dtype=torch.float32), True)
            self.resolution = int(f["resolution"])
            self.first = torch.tensor([int(c) for c in f["first"]], dtype=torch.int64)
        self.background = torch.tensor(manifest["scene"]["background"], dtype=torch.float32)
        self.step = float(np.float32(s["step"]))
        self.max_steps = int(s["max_steps"])
        self.early_termination = float(s["early_termination"])


def load_baked(bundle: Path, verify: bool = True) -> tuple[dict, BakedScene]:
    """Manifest and scene of a baked bundle; every problem a one-line BundleError naming the file."""
    from .bundle import read_manifest
    manifest = read_manifest(bundle)
    if manifest.get("kind") != BAKED_KIND:
        raise BundleError(f"{Path(bundle) / 'manifest.json'}: not a baked bundle (kind {manifest.get('kind')!r})")
    if "dims" not in manifest.get("field", {}):
        raise BundleError(f"{Path(bundle) / 'manifest.json'}: a baked bundle of the first layout (no field.dims); "
                          "export it again with ppo-nerf export --format baked")
    tensors = read_tensors(bundle, manifest, verify)
    try:
        return manifest, BakedScene(manifest, tensors)
    except (KeyError, TypeError, ValueError, BundleError) as e:
        raise BundleError(f"{Path(bundle) / 'manifest.json'}: inconsistent with weights.bin ({e})") from None


def export_baked_run(run_dir: Path, output: Path, cfg: BakeConfig, include_source: bool = False,
                     device: Optional[torch.device] = None) -> ExportSummary:
    """Bake the run's latest checkpoint into a baked bundle at ``output``, its field run on ``device``
    (the CPU where None)."""
    from ppo_nerf.errors import PPONeRFError
    from ppo_nerf.eval.scene_info import read_scene_info
    from ppo_nerf.pipeline import load_run

    cfg_run, model, step, path = load_run(Path(run_dir), device or torch.device("cpu"))
    if not isinstance(model, NGPModel):
        raise PPONeRFError(f"{run_dir}: only hash-grid runs bake (this run's field is {cfg_run.model.field_type!r})")
    source = {"method": cfg_run.method, "checkpoint": path.name}
    if include_source:
        source["run"] = str(Path(run_dir).resolve())
    info = read_scene_info(Path(run_dir))
    if "camera_centres" not in info:  # a run from before scene.json had them: its dataset's, where it is at hand
        info["camera_centres"] = training_cameras(cfg_run)
    return export_baked(model, info, cfg_run.background, Path(output), step, source, cfg)


def training_cameras(cfg_run) -> Optional[list]:
    """The training cameras' centres read from the run's dataset, or None where it cannot be read."""
    from ppo_nerf.data.dataset import load_dataset
    from ppo_nerf.errors import PPONeRFError

    try:
        data = load_dataset(cfg_run.data, "train", cfg_run.downscale)
    except (PPONeRFError, OSError):
        return None
    return data.cameras.c2w[:, :3, 3].tolist()
