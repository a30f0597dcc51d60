"""Build a model from a config; save and load runs (config.json + checkpoints, see checkpoints.py)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import torch

from ppo_nerf.checkpoints import list_checkpoints, read_checkpoint
from ppo_nerf.configs import RunConfig, config_from_dict, config_to_dict
from ppo_nerf.errors import CheckpointError, PPONeRFError
from ppo_nerf.fields.nerf import NeRFField
from ppo_nerf.fields.ngp import NGPField
from ppo_nerf.files import write_json
from ppo_nerf.models import Model, NGPModel, VanillaNeRFModel
from ppo_nerf.samplers.hierarchical import HierarchicalSampler
from ppo_nerf.samplers.occupancy import OccupancyGridSampler
from ppo_nerf.samplers.ppo import PPOSampler
from ppo_nerf.samplers.uniform import UniformSampler


def resolve_device(name: str) -> torch.device:
    if name == "auto":
        return torch.device("cuda" if torch.cuda.is_available() else "cpu")
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PPONeRFError(f"--device {name}: CUDA is not available on this machine (try --device cpu)")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise PPONeRFError(f"--device {name!r}: expected auto, cpu or cuda")
    return torch.device(name)


def build_model(cfg: RunConfig, aabb: torch.Tensor) -> Model:
    """The model of ``cfg`` over the box ``aabb`` (2, 3): the scene box, or the inner box of an
    unbounded scene (``cfg.model.unbounded``)."""
    m = cfg.model
    kind = m.sampler.kind
    if m.field_type == "nerf":
        if kind != "hierarchical":
            raise PPONeRFError(f"the nerf field needs the hierarchical sampler, not {kind!r}")
        return VanillaNeRFModel(NeRFField(m.nerf, aabb), NeRFField(m.nerf, aabb), HierarchicalSampler(m.sampler.hierarchical))
    if m.field_type != "ngp":
        raise PPONeRFError(f"unknown field {m.field_type!r}: expected ngp or nerf")
    unbounded = bool(m.unbounded)
    field = NGPField(m.ngp, aabb, unbounded)
    if kind == "uniform":
        sampler = UniformSampler(m.sampler.uniform)
    elif kind == "occupancy":
        sampler = OccupancyGridSampler(m.sampler.occupancy, aabb, unbounded)
    elif kind == "ppo":
        sampler = PPOSampler(m.sampler.ppo, aabb, unbounded)
    else:
        raise PPONeRFError(f"unknown sampler {kind!r}")
    return NGPModel(field, sampler)


def model_state(model: Model, aabb: torch.Tensor) -> dict:
    """What a checkpoint needs to rebuild the model: its state dict on the CPU and the scene box."""
    return {"aabb": aabb.cpu(), "model": {k: v.detach().cpu() for k, v in model.state_dict().items()}}


def save_config(run_dir: Path, cfg: RunConfig) -> None:
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    write_json(Path(run_dir) / "config.json", config_to_dict(cfg))


def load_config(run_dir: Path) -> RunConfig:
    path = Path(run_dir) / "config.json"
    if not Path(run_dir).is_dir():
        raise CheckpointError(f"{run_dir}: run folder not found")
    if not path.is_file():
        raise CheckpointError(f"{path}: missing (is {run_dir} a run folder made by `ppo-nerf train`?)")
    try:
        data = json.loads(path.read_text())
        return config_from_dict(RunConfig, data)
    except json.JSONDecodeError as e:
        raise CheckpointError(f"{path}: malformed JSON at line {e.lineno} column {e.colno}: {e.msg}") from None
    except (PPONeRFError, TypeError) as e:
        raise CheckpointError(f"{path}: not a valid run config: {e}") from None


def load_run(run_dir: Path, device: torch.device, checkpoint: Optional[Path] = None) -> tuple[RunConfig, Model, int, Path]:
    """Config, model with its weights on `device` (eval mode), step, checkpoint path.

    The latest checkpoint unless one is named; it is verified (checkpoints.read_checkpoint), and a
    corrupt one is an error, not silently replaced by an older one (`train --resume` falls back)."""
    cfg = load_config(run_dir)
    ckpts = list_checkpoints(run_dir)
    path = Path(checkpoint) if checkpoint else (ckpts[-1] if ckpts else None)
    if path is None:
        raise CheckpointError(f"{Path(run_dir) / 'checkpoints'}: no checkpoint found")
    state = read_checkpoint(path)
    return cfg, restore_model(cfg, state, path).to(device).eval(), int(state["step"]), path


def restore_model(cfg: RunConfig, state: dict, path: Path) -> Model:
    """The model of ``cfg`` with a checkpoint's weights (CheckpointError naming ``path`` if they do not fit)."""
    try:
        model = build_model(cfg, state["aabb"])
        model.load_state_dict(state["model"])
    except PPONeRFError:
        raise
    except Exception as e:  # another preset's or another size's weights
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: corrupt or incompatible checkpoint ({msg[:200]})") from None
    return model
