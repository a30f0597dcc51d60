"""Read a web bundle back into the project's PyTorch renderer (the reference the viewer must match).

``load_bundle(path, mode)`` rebuilds an ``NGPModel`` from manifest.json + weights.bin: the float16
weights (int8 ones decoded to float16 by ``web.quantize.dequantize``, the rule loader.js follows), the
uint8 grid opacities and the occupancy bitfield, exactly as the viewer uploads them,
with the sampler of the requested mode and the bundle's early termination. Rendering that model
with ``eval.render.render_view`` is what the browser's frame is compared against.
"""

from __future__ import annotations

import hashlib
import json
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig
from ppo_nerf.models import NGPModel
from ppo_nerf.samplers.occupancy import OccupancyGridConfig, OccupancyGridSampler
from ppo_nerf.samplers.ppo import PPOSampler, PPOSamplerConfig
from ppo_nerf.samplers.uniform import UniformSampler, UniformSamplerConfig

from .export import FORMAT, FORMAT_VERSION
from .quantize import SCHEME, dequantize


class BundleError(PPONeRFError):
    """A bundle folder, its manifest or weights.bin is missing, corrupt or of another version."""


def read_manifest(bundle: Path) -> dict:
    path = Path(bundle) / "manifest.json"
    try:
        manifest = json.loads(path.read_text())
    except FileNotFoundError:
        raise BundleError(f"{path}: missing (is {bundle} a bundle made by `ppo-nerf export`?)") from None
    except json.JSONDecodeError as e:
        raise BundleError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except (OSError, UnicodeDecodeError) as e:
        raise BundleError(f"{path}: cannot be read ({e})") from None
    if not isinstance(manifest, dict):
        raise BundleError(f"{path}: not a JSON object")
    version = manifest.get("format_version")
    if manifest.get("format") == FORMAT and version != FORMAT_VERSION:
        raise BundleError(f"{path}: a {FORMAT} bundle of format version {version!r}, this version reads "
                          f"v{FORMAT_VERSION}: re-export it with `ppo-nerf export --run RUN --output {Path(bundle)}`")
    if manifest.get("format") != FORMAT:
        raise BundleError(f"{path}: not a {FORMAT} v{FORMAT_VERSION} manifest "
                          f"(format {manifest.get('format')!r}, version {version!r})")
    missing = [k for k in ("scene", "camera", "field", "sampler", "tensors", "weights") if k not in manifest]
    w = manifest.get("weights")
    if not missing and not (isinstance(w, dict) and all(k in w for k in ("file", "bytes", "sha256"))):
        missing = ["weights.file/bytes/sha256"]
    if missing:
        raise BundleError(f"{path}: incomplete manifest, no {', '.join(missing)}")
    if Path(w["file"]).name != w["file"]:
        raise BundleError(f"{path}: weights file {w['file']!r} must be a plain file name in the bundle")
    return manifest


def check_bundle(bundle: Path) -> dict:
    """The manifest of a bundle whose files are all there (weights.bin of the stated size); raises BundleError."""
    bundle = Path(bundle)
    if not bundle.is_dir():
        raise BundleError(f"{bundle}: bundle folder not found")
    manifest = read_manifest(bundle)
    for name in ("index.html", "main.js"):
        if not (bundle / name).is_file():
            raise BundleError(f"{bundle / name}: missing (export the run again)")
    weights = bundle / manifest["weights"]["file"]
    size = weights.stat().st_size if weights.is_file() else None
    if size != manifest["weights"]["bytes"]:
        raise BundleError(f"{weights}: {'missing' if size is None else f'{size} bytes'}, the manifest says "
                          f"{manifest['weights']['bytes']}")
    return manifest


def read_tensors(bundle: Path, manifest: dict, verify: bool = True) -> dict[str, np.ndarray]:
    """Every tensor as stored (int8, float16, float32, uint8 views of weights.bin)."""
    path = Path(bundle) / manifest["weights"]["file"]
    try:
        blob = path.read_bytes()
    except FileNotFoundError:
        raise BundleError(f"{path}: missing") from None
    except OSError as e:
        raise BundleError(f"{path}: cannot be read ({e})") from None
    if len(blob) != manifest["weights"]["bytes"]:
        raise BundleError(f"{path}: {len(blob)} bytes, the manifest says {manifest['weights']['bytes']} (truncated?)")
    if verify and hashlib.sha256(blob).hexdigest() != manifest["weights"]["sha256"]:
        raise BundleError(f"{path}: SHA-256 does not match the manifest (corrupt or from another export)")
    out = {}
    for name, t in manifest["tensors"].items():
        arr = np.frombuffer(blob, dtype=np.dtype(t["dtype"]), count=int(np.prod(t["shape"])), offset=t["offset"])
        out[name] = arr.reshape(t["shape"])
    return out


def decode_tensors(manifest: dict, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The stored tensors with every quantized one replaced by its float16 decode (what the viewer uploads)."""
    out = dict(tensors)
    for name, t in manifest["tensors"].items():
        qz = t.get("quantization")
        if qz is None:
            continue
        if qz.get("scheme") != SCHEME:
            raise BundleError(f"tensor {name}: quantization scheme {qz.get('scheme')!r} is not {SCHEME!r}")
        out[name] = dequantize(tensors[name], tensors[qz["scale"]], int(qz["block_rows"]))
    return out


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a.astype(np.float32))


def _load_linear(seq: torch.nn.Sequential, names: list[str], tensors: dict) -> None:
    linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
    if len(linears) != len(names):
        raise BundleError(f"the manifest lists {len(names)} layers, the model has {len(linears)}")
    for lin, name in zip(linears, names):
        lin.weight.copy_(_f32(tensors[f"{name}.weight"]))
        lin.bias.copy_(_f32(tensors[f"{name}.bias"]))


def _load_grid(grid: OccupancyGridSampler, occ: dict, tensors: dict) -> None:
    n = occ["resolution"] ** 3
    bits = np.unpackbits(tensors[occ["occupied"]], bitorder="little")[:n].astype(bool)
    grid.binary.copy_(torch.from_numpy(bits))
    if occ.get("alpha"):
        grid.occs.copy_(_f32(tensors[occ["alpha"]]) / 255.0)
    else:
        grid.occs.copy_(torch.from_numpy(bits.astype(np.float32)))


def build_field(manifest: dict, tensors: dict) -> NGPField:
    f = manifest["field"]
    g = f["grid"]
    grid_cfg = HashGridConfig(n_levels=g["n_levels"], n_features_per_level=g["n_features_per_level"],
                              log2_hashmap_size=g["log2_hashmap_size"], base_resolution=g["base_resolution"],
                              max_resolution=g["max_resolution"])
    cfg = NGPFieldConfig(grid=grid_cfg, hidden_dim=f["hidden_dim"], geo_feat_dim=f["geo_feat_dim"],
                         sh_degree=f["sh_degree"], density_bias=f["density_bias"])
    field = NGPField(cfg, torch.tensor(manifest["scene"]["aabb"], dtype=torch.float32))
    with torch.no_grad():
        field.encoding.params.copy_(_f32(tensors[g["table"]]))
        _load_linear(field.density_mlp, f["density_mlp"], tensors)
        _load_linear(field.color_mlp, f["color_mlp"], tensors)
    return field


def build_sampler(manifest: dict, tensors: dict, mode: str):
    s = manifest["sampler"]
    if mode not in s["modes"]:
        raise BundleError(f"sampler {mode!r} is not in this bundle (it has {', '.join(s['modes'])})")
    aabb = torch.tensor(manifest["scene"]["aabb"], dtype=torch.float32)
    n_bins, et = s["n_bins"], s["early_termination"]
    if mode == "uniform":
        return UniformSampler(UniformSamplerConfig(n_bins=n_bins, stratified=False))
    occ = s["occupancy"]
    occ_cfg = OccupancyGridConfig(resolution=occ["resolution"], n_bins=n_bins, early_termination=et)
    with torch.no_grad():
        if mode == "occupancy":
            grid = OccupancyGridSampler(occ_cfg, aabb)
            _load_grid(grid, occ, tensors)
            return grid
        p = s["ppo"]
        cfg = PPOSamplerConfig(n_bins=n_bins, pos_freqs=p["pos_freqs"], dir_freqs=p["dir_freqs"],
                               occupancy_state=p["occupancy_state"], occupancy_gate=p["occupancy_gate"],
                               hidden_dim=p["hidden_dim"], hidden_layers=p["hidden_layers"], threshold=p["threshold"],
                               early_termination=et, occupancy=occ_cfg)
        sampler = PPOSampler(cfg, aabb)
        _load_grid(sampler.grid, occ, tensors)
        _load_linear(sampler.actor, p["policy"], tensors)
    return sampler


def load_bundle(bundle: Path, mode: Optional[str] = None, device: torch.device = torch.device("cpu"),
                verify: bool = True) -> tuple[dict, NGPModel]:
    """Manifest and an eval-mode NGPModel with the bundle's (dequantised) weights and the sampler ``mode``
    (default: the bundle's own kind)."""
    manifest = read_manifest(bundle)
    try:
        tensors = decode_tensors(manifest, read_tensors(bundle, manifest, verify))
        model = NGPModel(build_field(manifest, tensors), build_sampler(manifest, tensors, mode or manifest["sampler"]["kind"]))
    except BundleError:
        raise
    except (KeyError, ValueError, TypeError, RuntimeError) as e:
        raise BundleError(f"{Path(bundle) / 'manifest.json'}: inconsistent with weights.bin ({type(e).__name__}: {e})") from None
    return manifest, model.to(device).eval()
