"""Build a model from a config; save and load runs (config.json + checkpoints, see checkpoints.py)."""

from __future__ import annotations

import copy
import json
from pathlib import Path
from typing import Optional

import torch

from ppo_nerf import sizes
from ppo_nerf.checkpoints import list_checkpoints, read_checkpoint
from ppo_nerf.configs import RunConfig, config_from_dict, config_to_dict
from ppo_nerf.data.dataset import SceneDataset
from ppo_nerf.errors import CheckpointError, PPONeRFError, TrainingError
from ppo_nerf.fields.nerf import NeRFField
from ppo_nerf.fields.ngp import NGPField, max_resolution_from_scene
from ppo_nerf.fields.precision import allow_tf32
from ppo_nerf.files import write_json
from ppo_nerf.models import Model, NGPModel, ProposalModel, VanillaNeRFModel
from ppo_nerf.samplers.hierarchical import HierarchicalSampler
from ppo_nerf.samplers.occupancy import OccupancyGrid, OccupancyGridSampler
from ppo_nerf.samplers.ppo import PPOSampler
from ppo_nerf.samplers.ppo_agent import PPOAgent
from ppo_nerf.samplers.proposal import ProposalSampler
from ppo_nerf.samplers.uniform import UniformSampler
from ppo_nerf.sizes import AUTO, Size
from ppo_nerf.space import SceneSpace


def resolve_device(name: str) -> torch.device:
    """``--device`` as a torch device (auto: CUDA where available). Every command that computes
    comes through here, so this is where a CUDA device gets its process-wide settings (TF32
    matmuls, fields/precision.py); a CPU device changes nothing."""
    if name == "auto":
        name = "cuda" if torch.cuda.is_available() else "cpu"
    if name.startswith("cuda") and not torch.cuda.is_available():
        raise PPONeRFError(f"--device {name}: CUDA is not available on this machine (try --device cpu)")
    if name not in ("cpu",) and not name.startswith("cuda"):
        raise PPONeRFError(f"--device {name!r}: expected auto, cpu or cuda")
    device = torch.device(name)
    allow_tf32(device)
    return device


def fit_to_scene(cfg: RunConfig, data: SceneDataset) -> tuple[RunConfig, torch.Tensor]:
    """``cfg`` with what the scene decides filled in, and the box (2, 3) the model is built over.

    Returns a new config (``cfg`` is not changed): bounded or unbounded (``model.unbounded``, chosen
    from the data where it is None: unbounded where the instant-ngp ``aabb_scale`` is above 1), and
    the hash grid's N_max from the images and the cameras where ``auto_max_resolution`` asks, and
    the appearance embedding's rows (the training images) where ``ngp.appearance_dim`` asks. The
    trainer saves that config, so eval, render and export rebuild the same model without the data.
    The box is the scene box, or an unbounded scene's inner box."""
    cfg = copy.deepcopy(cfg)
    m = cfg.model
    if m.unbounded is None:
        m.unbounded = m.field_type == "ngp" and data.aabb_scale > 1
    if m.unbounded and m.field_type != "ngp":
        raise TrainingError(f"{cfg.method}: an unbounded scene needs the hash-grid field (model.unbounded=false "
                           "trains the original NeRF inside the scene box)")
    box = data.inner_aabb if m.unbounded else data.aabb
    if m.field_type == "ngp" and m.auto_max_resolution:
        m.ngp.grid.max_resolution = max_resolution_from_scene(box, data.focal, data.camera_distance,
                                                              unbounded=bool(m.unbounded))
    if m.field_type == "ngp" and m.ngp.appearance_dim > 0:
        if m.ngp.appearance_images not in (0, len(data)):  # a resumed run's codes are its images'
            raise TrainingError(f"the run has appearance codes for {m.ngp.appearance_images} training images; "
                                f"the data has {len(data)}")
        m.ngp.appearance_images = len(data)
    return cfg, box


def build_model(cfg: RunConfig, aabb: torch.Tensor) -> Model:
    """The model of ``cfg`` over the box ``aabb`` (2, 3): the scene box, or the inner box of an
    unbounded scene (``cfg.model.unbounded``)."""
    m = cfg.model
    kind = m.sampler.kind
    if m.field_type == "nerf":
        if kind != "hierarchical":
            raise PPONeRFError(f"the nerf field needs the hierarchical sampler, not {kind!r}")
        space = SceneSpace(aabb)
        return VanillaNeRFModel(space, NeRFField(m.nerf, space), NeRFField(m.nerf, space),
                                HierarchicalSampler(m.sampler.hierarchical))
    if m.field_type != "ngp":
        raise PPONeRFError(f"unknown field {m.field_type!r}: expected ngp or nerf")
    space = SceneSpace(aabb, bool(m.unbounded))
    field = NGPField(m.ngp, space)
    if kind == "uniform":
        return NGPModel(space, field, UniformSampler(m.sampler.uniform))
    if kind == "occupancy":
        grid = OccupancyGrid(m.sampler.occupancy, space)
        return NGPModel(space, field, OccupancyGridSampler(m.sampler.occupancy, grid), grid=grid)
    if kind == "proposal":
        return ProposalModel(space, field, ProposalSampler(m.sampler.proposal, space))
    if kind == "ppo":
        c = m.sampler.ppo
        grid = OccupancyGrid(c.occupancy, space) if c.uses_grid else None
        agent = PPOAgent(c, space)
        return NGPModel(space, field, PPOSampler(c, agent, grid), grid=grid, agent=agent)
    raise PPONeRFError(f"unknown sampler {kind!r}")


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


def load_run(run_dir: Path, device: torch.device, checkpoint: Optional[Path] = None,
             render_chunk: Size = AUTO) -> tuple[RunConfig, Model, int, Path]:
    """Config, model with its weights on `device` (eval mode), step, checkpoint path.

    The latest checkpoint unless one is named; it is verified (checkpoints.read_checkpoint), and a
    corrupt one is an error, not silently replaced by an older one (`train --resume` falls back).
    The config's sizes are numbers for ``device`` (sizes.for_device): the render chunk is
    ``render_chunk`` where that is a number (a command's ``--render-chunk``), else the run's own,
    "auto" being the device's."""
    cfg = sizes.for_device(load_config(run_dir), device, render_chunk)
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
        model.load_state_dict(upgrade_state_dict(state["model"], model))
    except PPONeRFError:
        raise
    except Exception as e:  # another preset's or another size's weights
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: corrupt or incompatible checkpoint ({msg[:200]})") from None
    return model


# Where a state dict's entries lived before the model owned its box, its grid and its agent.
_RENAMED = (("sampler.grid.", "grid."), ("sampler.actor.", "agent.actor."), ("sampler.critic.", "agent.critic."),
            ("sampler.occs", "grid.occs"), ("sampler.binary", "grid.binary"))


def upgrade_state_dict(state: dict, model: Model) -> dict:
    """A state dict of an earlier layout in this one: the per-part ``aabb`` buffers dropped (the box is
    the checkpoint's ``aabb``), the grid and the agent under the model's names; a grid the model does
    not keep (one the agent never read, hence never refreshed) left out."""
    out = {}
    for key, value in state.items():
        if key.rpartition(".")[2] == "aabb":  # the model's own box is not in its state dict
            continue
        for old, new in _RENAMED:
            if key.startswith(old):
                key = new + key[len(old):]
                break
        if key.startswith("grid.") and model.grid is None:
            continue
        out[key] = value
    return out
