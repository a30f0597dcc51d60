"""`ppo-nerf export`: a trained run -> a self-contained web bundle any static host can serve.

BUNDLE/
  manifest.json   format version, scene box, background, default camera, ``model`` (the bundle
                  model's config), what the viewer's shaders read (``field``, ``sampler``), every
                  tensor's dtype/shape/byte offset under its state_dict name, SHA-256 of weights.bin
  weights.bin     the tensors back to back: the hash table as int8 with per-level scales (``--precision
                  q8``, the default; web/quantize.py) or float16 (``f16``), float16 MLP and policy
                  weights, the uint8 occupancy bitfield and opacities
  index.html, *.js, style.css   the WebGL2 viewer (plain ES modules, no build step)

Tensors keep PyTorch's names and layout (a Linear's weight is (out, in)); the viewer repacks them for
its shaders. The PyTorch side reads the same file back with ``ppo_nerf.web.bundle.load_bundle``:
``pipeline.build_model`` of ``model``, then the tensors by name (web/model_state.py).
"""

from __future__ import annotations

import gzip
import hashlib
import json
import math
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ppo_nerf import __version__
from ppo_nerf.configs import ModelConfig, config_to_dict
from ppo_nerf.encodings.hash_grid_reference import PRIMES
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.eval.scene_info import read_scene_info
from ppo_nerf.files import atomic_write_bytes
from ppo_nerf.models import NGPModel, ProposalModel
from ppo_nerf.pipeline import load_run
from ppo_nerf.samplers.occupancy import OccupancyGrid
from ppo_nerf.space import FAR_PLANE

from .model_state import bins_of, bundle_config, bundle_grid, bundle_state, modes_of
from .quantize import DECODE, SCHEME, level_scales, quantize

FORMAT = "ppo-nerf-web"
FORMAT_VERSION = 3
"""2: int8 tensors with scales (``quantization`` in a tensor's entry), no local path unless asked for;
3: ``model``, the bundle model's config, and tensors under its state_dict names (web/model_state.py)."""
PRECISIONS = ("q8", "f16")
"""q8: int8 hash table with one scale per level (stored per block of rows), float16 MLPs and policy;
f16: every weight float16 (what the exactness tests compare)."""
DEFAULT_PRECISION = "q8"
HASH_BLOCK_ROWS = 1024
"""Rows of the hash table per stored scale (a level's scale repeated over its blocks)."""
STATIC_DIR = Path(__file__).parent / "static"
ALIGN = 64
"""Byte alignment of every tensor in weights.bin (typed-array views need at least 2)."""
DEFAULT_EARLY_TERMINATION = 1e-4
"""Transmittance below which the web renderer stops marching (occupancy and PPO modes)."""


@dataclass
class ExportSummary:
    """What an export wrote, for the one-line summary the CLI prints."""

    bundle: str
    """The bundle folder."""
    total_bytes: int
    """Size of every file in the bundle."""
    weights_bytes: int
    """Size of weights.bin."""
    weights_gzip_bytes: int
    """weights.bin after gzip -6 (what a static host that compresses would send)."""
    parts: dict
    """Bytes per group of tensors: hash_table, mlps, policy, occupancy."""
    modes: list
    """Samplers the viewer offers for this bundle, preferred first."""
    step: int
    """Training step of the exported checkpoint."""
    precision: str = DEFAULT_PRECISION
    """q8 or f16 (``PRECISIONS``)."""


class _Writer:
    """Appends tensors to one binary blob and records where each one lives."""

    def __init__(self) -> None:
        self.chunks: list[bytes] = []
        self.size = 0
        self.tensors: dict[str, dict] = {}

    def add(self, name: str, array: np.ndarray, **extra) -> None:
        pad = (-self.size) % ALIGN
        if pad:
            self.chunks.append(b"\0" * pad)
            self.size += pad
        data = np.ascontiguousarray(array).tobytes()
        self.tensors[name] = {"dtype": str(array.dtype), "shape": list(array.shape), "offset": self.size,
                              "nbytes": len(data), **extra}
        self.chunks.append(data)
        self.size += len(data)

    def add_f16(self, name: str, t: torch.Tensor) -> None:
        self.add(name, t.detach().cpu().to(torch.float16).numpy())

    def add_q8(self, name: str, x: np.ndarray, scales: np.ndarray, block_rows: int) -> None:
        """int8 ``name`` and its float32 scales ``name.scale``, decoded as web/quantize.py says."""
        scale = f"{name}.scale"
        self.add(name, quantize(x, scales, block_rows), quantization={
            "scheme": SCHEME, "scale": scale, "block_rows": block_rows, "bits": 8, "decode": DECODE})
        self.add(scale, scales.astype(np.float32))

    def blob(self) -> bytes:
        return b"".join(self.chunks)


def pack_bits(binary: torch.Tensor) -> np.ndarray:
    """Bool (n,) -> uint8 (ceil(n/8),); cell c is bit (c & 7) of byte (c >> 3), little-endian."""
    return np.packbits(binary.detach().cpu().numpy().astype(np.uint8), bitorder="little")


def quantize_unit(x: torch.Tensor) -> np.ndarray:
    """Values in [0, 1] (clamped) -> uint8 round(x * 255)."""
    return torch.round(x.detach().cpu().float().clamp(0.0, 1.0) * 255.0).to(torch.uint8).numpy()


BITS = {"scheme": "bits", "decode": "value c is bit (c & 7) of byte (c >> 3), little-endian"}
"""``storage`` of a bool tensor: packed 8 to a byte (``count`` values)."""
UNIT8 = {"scheme": "unit8", "decode": "x / 255"}
"""``storage`` of a tensor of values in [0, 1] (the grid's opacities): uint8 round(x * 255)."""


def write_state(state: dict[str, torch.Tensor], layout, precision: str) -> _Writer:
    """The bundle model's state (web/model_state.py) as weights.bin, each tensor under its state_dict
    name: the hash table q8 or float16, bools packed to bits, opacities as uint8, the rest float16."""
    w = _Writer()
    for name, t in state.items():
        if name == "field.encoding.params" and precision == "q8":  # (n_rows, F)
            table = t.cpu().float().numpy()
            w.add_q8(name, table, level_scales(table, layout.offsets, layout.sizes, HASH_BLOCK_ROWS), HASH_BLOCK_ROWS)
        elif t.dtype == torch.bool:
            w.add(name, pack_bits(t), storage={**BITS, "count": t.numel()})
        elif name == "grid.occs":
            w.add(name, quantize_unit(t), storage=UNIT8)
        else:
            w.add_f16(name, t)
    return w


def _linear_names(state: dict, prefix: str) -> list[str]:
    """The Linear layers under ``prefix`` (each has ``.weight`` (out, in) and ``.bias``), in order."""
    return [k[: -len(".weight")] for k in state if k.startswith(prefix + ".") and k.endswith(".weight")]


def _grid_entry(grid: OccupancyGrid, state: dict) -> dict:
    return {"resolution": grid.cfg.resolution, "index": "(i * r + j) * r + k, i along x, k along z",
            "occupied": "grid.binary", "alpha": "grid.occs" if "grid.occs" in state else None,
            "occupied_fraction": float(grid.binary.float().mean())}


def field_section(cfg: ModelConfig, layout, state: dict) -> dict:
    """What the viewer's field shader reads: the hash grid's layout and the MLPs' tensor names, with the
    settings it compiles in (copied from ``cfg.ngp``, which PyTorch reads)."""
    fc = cfg.ngp
    return {
        "type": "ngp",
        "grid": {**{k: v for k, v in asdict(fc.grid).items() if k not in ("backend", "init_scale")},
                 "resolutions": list(layout.resolutions), "offsets": list(layout.offsets), "sizes": list(layout.sizes),
                 "dense": list(layout.dense), "n_rows": layout.n_rows, "hashmap_size": layout.hashmap_size,
                 "primes": list(PRIMES), "table": "field.encoding.params",
                 "convention": "pos = x * N_l, corner = min(floor(pos), N_l - 1); dense levels index "
                               "x + y (N+1) + z (N+1)^2, hashed levels (x*p0 ^ y*p1 ^ z*p2) & (T-1)"},
        "hidden_dim": fc.hidden_dim, "geo_feat_dim": fc.geo_feat_dim, "sh_degree": fc.sh_degree,
        "density_bias": fc.density_bias, "density_activation": "exp(min(h0 + density_bias, 15))",
        "color_input": "[SH(direction) (degree^2), geo features (h1..)]", "color_activation": "sigmoid",
        "hidden_activation": "relu", "density_mlp": _linear_names(state, "field.density_mlp"),
        "color_mlp": _linear_names(state, "field.color_mlp"),
    }


def sampler_section(cfg: ModelConfig, model: NGPModel, grid: Optional[OccupancyGrid], state: dict,
                    early_termination: float) -> dict:
    """What the viewer's marching and policy passes read, from the bundle model's config."""
    kind = cfg.sampler.kind
    bins = ("equal steps of the contracted layout (scene.bins)" if model.space.unbounded
            else "uniform over the ray's segment inside the box")
    section: dict = {"kind": kind, "modes": modes_of(cfg), "n_bins": bins_of(cfg),
                     "bins": f"{bins}, midpoint evaluation", "early_termination": early_termination}
    if kind == "ppo":
        c = cfg.sampler.ppo
        section["occupancy"] = _grid_entry(grid, state)
        section["ppo"] = {
            "pos_freqs": c.pos_freqs, "dir_freqs": c.dir_freqs, "occupancy_state": c.occupancy_state,
            "occupancy_gate": c.occupancy_gate, "threshold": c.threshold, "hidden_dim": c.hidden_dim,
            "hidden_layers": c.hidden_layers, "state_dim": model.agent.state_dim,
            "policy": _linear_names(state, "agent.actor"),
            "state": "[Fourier((origin - centre) / half_extent, pos_freqs), Fourier(direction, dir_freqs), "
                     "grid alpha or bits at the n_bins midpoints]; Fourier(x, L) = [x, sin(2^k pi x), "
                     "cos(2^k pi x) for k < L]",
            "centre": model.space.centre.tolist(),
            "half_extent": float(model.space.half),
        }
    elif kind == "occupancy":
        section["occupancy"] = _grid_entry(grid, state)
        if isinstance(model, ProposalModel):
            section["occupancy"]["distilled"] = "from the field's density at export (trained with proposal networks)"
    return section


def _scene_section(model: NGPModel, background) -> dict:
    """The box the model covers (the inner box of an unbounded scene) and how rays and bins are laid out."""
    space = model.space
    section = {"aabb": [list(map(float, r)) for r in space.aabb.cpu()], "unbounded": bool(space.unbounded),
               "near": 0.0, "background": [float(c) for c in background]}
    if space.unbounded:
        section.update(far_plane=FAR_PLANE, far="near + far_plane * half the box's largest side",
                       ray_segment="near 0 to the far plane; the slab test against aabb gives the inner segment "
                                   "(the closest approach where it misses)",
                       contraction="mip-NeRF 360 in the max norm, the box as [-1, 1]^3, into [-2, 2]^3 -> grids' [0, 1]^3",
                       bins="n_bins equal steps of s: 1 - 1/(1 + u) over the u half-sizes before and after the box, "
                            "linear through it (ppo_nerf/space.py)")
    else:
        section.update(far="exit from the box", ray_segment="slab test against aabb, near clamped at 0")
    return section


def _camera_section(info: dict, target: list[float]) -> dict:
    return {
        "c2w": [v for row in info["first_c2w"] for v in row],
        "width": int(info["width"]), "height": int(info["height"]), "fov_x": float(info["fov_x"]),
        "focal": float(info["focal"]), "convention": "camera-to-world, row-major, OpenGL: +x right, +y up, "
                                                      "looks down -z; pixel centres at (x + 0.5, y + 0.5)",
        "target": target, "up": [0.0, 0.0, 1.0],
        "distance": float(info["camera_distance"]),
    }


PARTS = ("hash_table", "mlps", "policy", "occupancy")


def tensor_part(name: str) -> str:
    """Which of ``PARTS`` a tensor belongs to (a scale goes with the tensor it scales)."""
    return ("hash_table" if name.startswith("field.encoding.params") else "mlps" if name.startswith("field.")
            else "policy" if name.startswith("agent.") else "occupancy")


def _group_bytes(tensors: dict) -> dict:
    parts = dict.fromkeys(PARTS, 0)
    for name, t in tensors.items():
        parts[tensor_part(name)] += t["nbytes"]
    return parts


def bundle_manifest(path: Path) -> Optional[dict]:
    """The JSON at ``path`` where it is a bundle's manifest (any format version), else None."""
    try:
        m = json.loads(path.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError):
        return None
    return m if isinstance(m, dict) and m.get("format") == FORMAT else None


def _check_precision(precision: str) -> None:
    if precision not in PRECISIONS:
        raise PPONeRFError(f"--precision must be one of {', '.join(PRECISIONS)}, got {precision!r}")


def _check_output(output: Path) -> None:
    if output.exists() and not output.is_dir():
        raise PPONeRFError(f"{output}: exists and is not a folder")
    if output.is_dir() and any(output.iterdir()) and bundle_manifest(output / "manifest.json") is None:
        raise PPONeRFError(f"{output}: folder is not empty and is not a {FORMAT} bundle; refusing to write a "
                           f"bundle over other files (pick an empty or new --output)")


def copy_viewer(output: Path) -> None:
    """The viewer's files, each written atomically and only where it differs (a live bundle is re-exported
    while a page may be loading it)."""
    for src in sorted(STATIC_DIR.iterdir()):
        if src.is_file() and src.suffix in (".html", ".js", ".css", ".svg", ".png"):
            data = src.read_bytes()
            dst = output / src.name
            if not dst.is_file() or dst.read_bytes() != data:
                atomic_write_bytes(dst, data)


def export_model(model: NGPModel, info: dict, background, output: Path, step: int, source: dict,
                 early_termination: float = DEFAULT_EARLY_TERMINATION, live: bool = False,
                 precision: str = DEFAULT_PRECISION) -> ExportSummary:
    """Write a bundle for an in-memory model (``train --view`` re-exports this way while training).
    ``source`` is published as is: put no local path in it unless the user asked for one."""
    output = Path(output)
    _check_precision(precision)
    _check_output(output)
    output.mkdir(parents=True, exist_ok=True)
    with torch.no_grad():
        grid = bundle_grid(model)
        cfg = bundle_config(model, grid)
        state = bundle_state(model, grid)
        layout = model.field.encoding.layout
        writer = write_state(state, layout, precision)
        field, sampler = field_section(cfg, layout, state), sampler_section(cfg, model, grid, state, early_termination)
    blob = writer.blob()
    digest = hashlib.sha256(blob).hexdigest()
    manifest = {
        "format": FORMAT, "format_version": FORMAT_VERSION, "created_by": f"ppo-nerf {__version__}",
        "precision": precision, "source": {**source, "step": int(step)}, "live": bool(live),
        "scene": _scene_section(model, background),
        "camera": _camera_section(info, model.space.centre.tolist()), "model": config_to_dict(cfg),
        "field": field, "sampler": sampler,
        "tensors": writer.tensors,
        "weights": {"file": "weights.bin", "bytes": len(blob), "sha256": digest},
    }
    copy_viewer(output)
    # weights first, manifest last: a page polling the manifest never sees a checksum without its file.
    atomic_write_bytes(output / "weights.bin", blob)
    atomic_write_bytes(output / "manifest.json", (json.dumps(manifest, indent=1) + "\n").encode())
    total = sum(p.stat().st_size for p in output.iterdir() if p.is_file() and not p.name.startswith("."))
    return ExportSummary(bundle=str(output), total_bytes=total, weights_bytes=len(blob),
                         weights_gzip_bytes=len(gzip.compress(blob, 6)) if not live else -1,
                         parts=_group_bytes(writer.tensors), modes=sampler["modes"], step=int(step),
                         precision=precision)


def export_run(run_dir: Path, output: Path, early_termination: float = DEFAULT_EARLY_TERMINATION,
               checkpoint: Optional[Path] = None, precision: str = DEFAULT_PRECISION,
               include_source: bool = False) -> ExportSummary:
    """Export the run's latest (or the given) checkpoint to a web bundle. The manifest names the method and
    the checkpoint file; the run's local path only with ``include_source``."""
    if not (0.0 <= early_termination < 1.0) or math.isnan(early_termination):
        raise PPONeRFError(f"--early-termination must be in [0, 1), got {early_termination}")
    cfg, model, step, path = load_run(Path(run_dir), torch.device("cpu"), checkpoint)
    if not isinstance(model, NGPModel):
        raise PPONeRFError(f"{run_dir}: only hash-grid runs export to the web (ngp-uniform, ngp-occ, ppo-nerf); "
                           f"this run's field is {cfg.model.field_type!r}")
    info = read_scene_info(Path(run_dir))
    source = {"method": cfg.method, "checkpoint": path.name}
    if include_source:
        source["run"] = str(Path(run_dir).resolve())
    return export_model(model, info, cfg.background, Path(output), step, source, early_termination,
                        precision=precision)


def format_summary(s: ExportSummary) -> str:
    mb = lambda n: f"{n / 2**20:.2f} MiB"  # noqa: E731
    parts = ", ".join(f"{k} {mb(v)}" for k, v in s.parts.items() if v)
    gz = f", {mb(s.weights_gzip_bytes)} gzipped" if s.weights_gzip_bytes >= 0 else ""
    return (f"exported step {s.step} ({s.precision}) to {s.bundle}: {mb(s.total_bytes)} in all; weights.bin {mb(s.weights_bytes)}"
            f"{gz} ({parts}); viewer modes: {', '.join(s.modes)}")
