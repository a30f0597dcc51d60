"""Read a web bundle back into the project's PyTorch renderer (the reference the viewer must match).

``load_bundle(path, mode)`` rebuilds an ``NGPModel`` from manifest.json + weights.bin: the manifest's
``model`` config through ``pipeline.build_model``, with the sampler of the requested mode and the
bundle's early termination, then the tensors by their state_dict names: the float16 weights (int8
ones decoded to float16 by ``web.quantize.dequantize``, the rule loader.js follows), the uint8 grid
opacities and the occupancy bitfield, exactly as the viewer uploads them. Rendering that model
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

from ppo_nerf import pipeline
from ppo_nerf.configs import ModelConfig, RunConfig, config_from_dict
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.models import NGPModel
from ppo_nerf.space import FAR_PLANE

from .export import FORMAT, FORMAT_VERSION
from .model_state import load_bundle_state, mode_config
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


def model_state(manifest: dict, tensors: dict[str, np.ndarray]) -> dict[str, torch.Tensor]:
    """The decoded tensors (``decode_tensors``) as the bundle model's state: float16 as float32, packed
    bits as bools, uint8 opacities as x / 255 (a tensor's ``storage``); the q8 scales are no state."""
    scales = {t["quantization"]["scale"] for t in manifest["tensors"].values() if t.get("quantization")}
    state = {}
    for name, a in tensors.items():
        if name in scales:
            continue
        storage = manifest["tensors"][name].get("storage")
        scheme = storage.get("scheme") if isinstance(storage, dict) else storage
        if scheme == "bits":
            count = storage.get("count")
            if not (_is_count(count) and count <= 8 * a.size and a.dtype == np.uint8):
                raise BundleError(f"tensor {name}: {count!r} bits do not fit its {a.size} bytes")
            state[name] = torch.from_numpy(np.unpackbits(a, bitorder="little")[:count].astype(bool))
        elif scheme == "unit8" and a.dtype == np.uint8:
            state[name] = torch.from_numpy(a.astype(np.float32)) / 255.0
        elif scheme is None and a.dtype in (np.float16, np.float32):
            state[name] = torch.from_numpy(a.astype(np.float32))
        else:
            raise BundleError(f"tensor {name}: {a.dtype} with storage {storage!r} is not one this version reads")
    return state


def _unbounded(manifest: dict) -> bool:
    """Whether the bundle's scene is unbounded (bundles before the key are bounded)."""
    value = manifest["scene"].get("unbounded", False)
    if not isinstance(value, bool):
        raise BundleError(f"scene.unbounded must be true or false, got {value!r}")
    if value and manifest["scene"].get("far_plane") != FAR_PLANE:
        raise BundleError(f"scene.far_plane {manifest['scene'].get('far_plane')!r}: this version reads unbounded "
                          f"bundles with far_plane {FAR_PLANE:g}")
    return value


def model_config(manifest: dict, state: dict[str, torch.Tensor]) -> ModelConfig:
    """The manifest's ``model``, checked where building it would loop over a corrupt number."""
    try:
        cfg = config_from_dict(ModelConfig, manifest["model"])
    except (PPONeRFError, TypeError) as e:
        raise BundleError(f"model: not a model config this version reads ({e})") from None
    if cfg.field_type != "ngp" or cfg.unbounded != _unbounded(manifest):
        raise BundleError(f"model: a {cfg.field_type!r} field, unbounded {cfg.unbounded!r}; the scene says "
                          f"a hash grid, unbounded {_unbounded(manifest)}")
    table = state.get("field.encoding.params")
    # the layout loops over the levels, the agent's builder over its layers: both bounded by the tensors
    if table is None or not (_is_count(cfg.ngp.grid.n_levels) and cfg.ngp.grid.n_levels <= len(table)):
        raise BundleError(f"model.ngp.grid.n_levels {cfg.ngp.grid.n_levels!r} does not fit the table "
                          f"'field.encoding.params'")
    layers = len([k for k in state if k.startswith("agent.actor.") and k.endswith(".weight")])
    if cfg.sampler.kind == "ppo" and not (_is_count(cfg.sampler.ppo.hidden_layers) and cfg.sampler.ppo.hidden_layers < layers):
        raise BundleError(f"model.sampler.ppo.hidden_layers {cfg.sampler.ppo.hidden_layers!r} does not match "
                          f"the actor's {layers} layers")
    return cfg


def build_model(manifest: dict, state: dict[str, torch.Tensor], mode: str) -> NGPModel:
    """The bundle's model with the sampler of ``mode`` and the bundle's early termination, over its
    scene box: ``pipeline.build_model`` of the manifest's config, then its tensors by name."""
    s = manifest["sampler"]
    if mode not in s["modes"]:
        raise BundleError(f"sampler {mode!r} is not in this bundle (it has {', '.join(s['modes'])})")
    cfg = mode_config(model_config(manifest, state), mode, s["early_termination"])
    # on the CPU even in the meta dry run: the space gives plain numbers (step sizes, the half-size)
    aabb = torch.tensor(manifest["scene"]["aabb"], dtype=torch.float32, device="cpu")
    model = pipeline.build_model(RunConfig(model=cfg), aabb)
    try:
        load_bundle_state(model, state)
    except PPONeRFError as e:
        raise BundleError(str(e)) from None
    return model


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
            state = model_state(manifest, tensors)
            # A dry run on the meta device first: every size the manifest gives is checked against the
            # tensors (load_bundle_state) before memory is allocated, so a corrupt manifest cannot ask for terabytes.
            with torch.device("meta"):
                build_model(manifest, state, mode)
            model = build_model(manifest, state, mode)
        except BundleError as e:  # the builders' (a layer count, a mode not in the bundle) name no file
            raise BundleError(f"{where}: {e}") from None
    except BundleError:
        raise
    except (KeyError, IndexError, ValueError, TypeError, RuntimeError, OverflowError) as e:
        raise BundleError(f"{where}: inconsistent with weights.bin ({type(e).__name__}: {e})") from None
    return manifest, model.to(device).eval()
