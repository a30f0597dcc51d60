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
import math
from pathlib import Path
from typing import Optional

import numpy as np
import torch

from ppo_nerf.encodings.hash_grid import HashGridConfig
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.fields.ngp import NGPField, NGPFieldConfig
from ppo_nerf.models import NGPModel
from ppo_nerf.samplers.occupancy import OccupancyGrid, OccupancyGridConfig, OccupancyGridSampler
from ppo_nerf.samplers.ppo import PPOSampler
from ppo_nerf.samplers.ppo_agent import PPOAgent
from ppo_nerf.samplers.ppo_config import PPOSamplerConfig
from ppo_nerf.samplers.uniform import UniformSampler, UniformSamplerConfig
from ppo_nerf.space import FAR_PLANE, SceneSpace

from .export import FORMAT, FORMAT_VERSION
from .quantize import SCHEME, dequantize

TENSOR_DTYPES = ("float16", "float32", "int8", "uint8")
"""The dtypes export writes and the viewer reads (int8 with float32 block scales: ``quantize``)."""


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
    if not isinstance(w["file"], str) or Path(w["file"]).name != w["file"]:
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
    if not isinstance(manifest["tensors"], dict):
        raise BundleError(f"{Path(bundle) / 'manifest.json'}: 'tensors' is not a JSON object")
    return {name: _tensor(blob, name, t, path) for name, t in manifest["tensors"].items()}


def _is_count(x) -> bool:
    return isinstance(x, int) and not isinstance(x, bool) and x >= 0


def _tensor(blob: bytes, name: str, t, path: Path) -> np.ndarray:
    """One tensor where its manifest entry places it in ``blob``; checked first, since numpy's own
    errors for a bad entry range from ValueError to OverflowError (a shape of 10**30)."""
    shape = t.get("shape") if isinstance(t, dict) else None
    if not (isinstance(t, dict) and t.get("dtype") in TENSOR_DTYPES and isinstance(shape, list)
            and all(_is_count(n) for n in shape) and _is_count(t.get("offset"))):
        raise BundleError(f"{path}: the manifest's entry for tensor {name!r} is not a dtype "
                          f"({' or '.join(TENSOR_DTYPES)}), a shape and an offset")
    dtype, count = np.dtype(t["dtype"]), math.prod(shape)
    if t["offset"] + count * dtype.itemsize > len(blob):
        raise BundleError(f"{path}: tensor {name!r} ({t['dtype']} {shape} at byte {t['offset']}) runs past the "
                          f"end of the file ({len(blob)} bytes)")
    return np.frombuffer(blob, dtype=dtype, count=count, offset=t["offset"]).reshape(shape)


def decode_tensors(manifest: dict, tensors: dict[str, np.ndarray]) -> dict[str, np.ndarray]:
    """The stored tensors with every quantized one replaced by its float16 decode (what the viewer uploads)."""
    out = dict(tensors)
    for name, t in manifest["tensors"].items():
        qz = t.get("quantization") if isinstance(t, dict) else None
        if qz is None:
            continue
        if not isinstance(qz, dict) or qz.get("scheme") != SCHEME:
            raise BundleError(f"tensor {name}: quantization {qz!r} is not the {SCHEME!r} scheme")
        scale, rows = qz.get("scale"), qz.get("block_rows")
        if scale not in tensors or not (_is_count(rows) and rows > 0) or tensors[name].dtype != np.int8:
            raise BundleError(f"tensor {name}: its quantization names no scale tensor, block size or int8 data")
        out[name] = dequantize(tensors[name], tensors[scale], rows)
    return out


def _f32(a: np.ndarray) -> torch.Tensor:
    return torch.from_numpy(a.astype(np.float32))


def _copy(dst: torch.Tensor, src: torch.Tensor, name: str) -> None:
    """``dst.copy_(src)`` without broadcasting: a tensor of another shape than the manifest's sizes make
    is a manifest that does not describe weights.bin."""
    if dst.shape != src.shape:
        raise BundleError(f"tensor {name!r} is {list(src.shape)}, the manifest's sizes make {list(dst.shape)}")
    dst.copy_(src)


def _load_linear(seq: torch.nn.Sequential, names: list[str], tensors: dict) -> None:
    linears = [m for m in seq if isinstance(m, torch.nn.Linear)]
    if len(linears) != len(names):
        raise BundleError(f"the manifest lists {len(names)} layers, the model has {len(linears)}")
    for lin, name in zip(linears, names):
        _copy(lin.weight, _f32(tensors[f"{name}.weight"]), f"{name}.weight")
        _copy(lin.bias, _f32(tensors[f"{name}.bias"]), f"{name}.bias")


def _load_grid(grid: OccupancyGrid, occ: dict, tensors: dict) -> None:
    n = occ["resolution"] ** 3
    bits = np.unpackbits(tensors[occ["occupied"]], bitorder="little")[:n].astype(bool)
    _copy(grid.binary, torch.from_numpy(bits), occ["occupied"])
    if occ.get("alpha"):
        _copy(grid.occs, _f32(tensors[occ["alpha"]]) / 255.0, occ["alpha"])
    else:
        grid.occs.copy_(torch.from_numpy(bits.astype(np.float32)))


def _unbounded(manifest: dict) -> bool:
    """Whether the bundle's scene is unbounded (bundles before the key are bounded)."""
    value = manifest["scene"].get("unbounded", False)
    if not isinstance(value, bool):
        raise BundleError(f"scene.unbounded must be true or false, got {value!r}")
    if value and manifest["scene"].get("far_plane") != FAR_PLANE:
        raise BundleError(f"scene.far_plane {manifest['scene'].get('far_plane')!r}: this version reads unbounded "
                          f"bundles with far_plane {FAR_PLANE:g}")
    return value


def build_field(manifest: dict, tensors: dict, space: SceneSpace) -> NGPField:
    f = manifest["field"]
    g = f["grid"]
    # the layout loops over the levels: their number is bounded by the table's rows (one at least each)
    if not (_is_count(g["n_levels"]) and g["n_levels"] <= len(tensors[g["table"]])):
        raise BundleError(f"field.grid.n_levels {g['n_levels']!r} does not fit the table {g['table']!r}")
    grid_cfg = HashGridConfig(n_levels=g["n_levels"], n_features_per_level=g["n_features_per_level"],
                              log2_hashmap_size=g["log2_hashmap_size"], base_resolution=g["base_resolution"],
                              max_resolution=g["max_resolution"])
    cfg = NGPFieldConfig(grid=grid_cfg, hidden_dim=f["hidden_dim"], geo_feat_dim=f["geo_feat_dim"],
                         sh_degree=f["sh_degree"], density_bias=f["density_bias"])
    field = NGPField(cfg, space)
    with torch.no_grad():
        _copy(field.encoding.params, _f32(tensors[g["table"]]), g["table"])
        _load_linear(field.density_mlp, f["density_mlp"], tensors)
        _load_linear(field.color_mlp, f["color_mlp"], tensors)
    return field


def build_model(manifest: dict, tensors: dict, mode: str) -> NGPModel:
    """The bundle's field with the sampler of ``mode``, over the bundle's scene box."""
    s = manifest["sampler"]
    if mode not in s["modes"]:
        raise BundleError(f"sampler {mode!r} is not in this bundle (it has {', '.join(s['modes'])})")
    # on the CPU even in the meta dry run: the space gives plain numbers (step sizes, the half-size)
    space = SceneSpace(torch.tensor(manifest["scene"]["aabb"], dtype=torch.float32, device="cpu"), _unbounded(manifest))
    field = build_field(manifest, tensors, space)
    n_bins, et = s["n_bins"], s["early_termination"]
    if mode == "uniform":
        return NGPModel(space, field, UniformSampler(UniformSamplerConfig(n_bins=n_bins, stratified=False)))
    occ = s["occupancy"]
    occ_cfg = OccupancyGridConfig(resolution=occ["resolution"], n_bins=n_bins, early_termination=et)
    grid = OccupancyGrid(occ_cfg, space)
    with torch.no_grad():
        _load_grid(grid, occ, tensors)
        if mode == "occupancy":
            return NGPModel(space, field, OccupancyGridSampler(occ_cfg, grid), grid=grid)
        p = s["ppo"]
        if not (_is_count(p["hidden_layers"]) and p["hidden_layers"] < len(p["policy"])):  # mlp() loops over them
            raise BundleError(f"sampler.ppo.hidden_layers {p['hidden_layers']!r} does not match the policy's "
                              f"{len(p['policy'])} layers")
        cfg = PPOSamplerConfig(n_bins=n_bins, pos_freqs=p["pos_freqs"], dir_freqs=p["dir_freqs"],
                               occupancy_state=p["occupancy_state"], occupancy_gate=p["occupancy_gate"],
                               hidden_dim=p["hidden_dim"], hidden_layers=p["hidden_layers"], threshold=p["threshold"],
                               early_termination=et, occupancy=occ_cfg)
        agent = PPOAgent(cfg, space)
        _load_linear(agent.actor, p["policy"], tensors)
    return NGPModel(space, field, PPOSampler(cfg, agent, grid), grid=grid, agent=agent)


def load_bundle(bundle: Path, mode: Optional[str] = None, device: torch.device = torch.device("cpu"),
                verify: bool = True) -> tuple[dict, NGPModel]:
    """Manifest and an eval-mode NGPModel with the bundle's (dequantised) weights and the sampler ``mode``
    (default: the bundle's own kind)."""
    manifest = read_manifest(bundle)
    where = Path(bundle) / "manifest.json"
    if manifest.get("kind", "neural") != "neural":  # web/baked_bundle.py reads a baked one
        raise BundleError(f"{where}: a {manifest['kind']} bundle, not a neural one (web.baked_bundle.load_baked reads it)")
    try:
        tensors = decode_tensors(manifest, read_tensors(bundle, manifest, verify))  # its own errors name weights.bin
        mode = mode or manifest["sampler"]["kind"]
        try:
            # A dry run on the meta device first: every size the manifest gives is checked against the
            # tensors (_copy) before memory is allocated, so a corrupt manifest cannot ask for terabytes.
            with torch.device("meta"):
                build_model(manifest, tensors, mode)
            model = build_model(manifest, tensors, mode)
        except BundleError as e:  # the builders' (a layer count, a mode not in the bundle) name no file
            raise BundleError(f"{where}: {e}") from None
    except BundleError:
        raise
    except (KeyError, IndexError, ValueError, TypeError, RuntimeError, OverflowError) as e:
        raise BundleError(f"{where}: inconsistent with weights.bin ({type(e).__name__}: {e})") from None
    return manifest, model.to(device).eval()
