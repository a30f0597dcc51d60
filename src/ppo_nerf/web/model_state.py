"""The model a neural bundle holds, in the model's own terms: its ``ModelConfig`` and its state under
the ``state_dict`` names.

Export writes ``bundle_config(model)`` into the manifest and ``bundle_state(model)`` into weights.bin;
the PyTorch side reads them back with ``pipeline.build_model`` and ``load_bundle_state``. A setting
added to a config travels with no edit here; only the viewer's shaders name what they read.

The bundle's model differs from the trained one where the viewer needs it to:
- the colour MLP takes [SH, geo] alone: an appearance embedding's mean code is folded into its
  first bias (``NGPField.color_mlp_folded``), an opponent colour basis into its last layer, and the
  coarse-to-fine level weights into the table;
- float32 everywhere (the browser's reference, whatever the run trained in);
- a proposal-sampled field has no proposal networks in the viewer: an occupancy grid distilled from
  its density skips the empty space instead (``distill_grid``), so its bundle is an occupancy model;
- the agent's critic stays behind (only the actor decides in the viewer).
"""

from __future__ import annotations

import dataclasses

import torch

from ppo_nerf.configs import ModelConfig, SamplerConfig
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.models import Model, NGPModel, ProposalModel
from ppo_nerf.samplers.occupancy import OccupancyGrid, distill_grid
from ppo_nerf.samplers.uniform import UniformSamplerConfig

LEFT_OUT = ("agent.critic.",)
"""State the bundle does not carry: a model built from its config keeps these at their initial values."""
MODES = ("ppo", "occupancy", "uniform")
"""The viewer's sampler modes, in the order a bundle prefers them."""


def bundle_grid(model: NGPModel) -> OccupancyGrid | None:
    """The occupancy grid the viewer marches with: the model's, one distilled from a proposal-sampled
    field's density, or, for an agent that never read a grid, an all-occupied one (its policy pass
    reads a grid); None for a uniform model."""
    if isinstance(model, ProposalModel):
        return distill_grid(model.density_fn, model.space)
    if model.grid is not None:
        return model.grid
    if model.agent is not None:
        return OccupancyGrid(model.agent.cfg.occupancy, model.space)
    return None


def bundle_config(model: NGPModel, grid: OccupancyGrid | None) -> ModelConfig:
    """The config of the model the bundle holds (see the module's docstring)."""
    ngp = dataclasses.replace(model.field.cfg, appearance_dim=0, appearance_images=0, coarse_to_fine=0.0,
                              color_basis="rgb", precision="fp32")
    if isinstance(model, ProposalModel):
        sampler = SamplerConfig(kind="occupancy", occupancy=grid.cfg)
    else:
        kind = "ppo" if model.agent is not None else "occupancy" if model.grid is not None else "uniform"
        sampler = SamplerConfig(kind=kind, **{kind: model.sampler.cfg})
    return ModelConfig(field_type="ngp", ngp=ngp, sampler=sampler, auto_max_resolution=False,
                       unbounded=bool(model.space.unbounded))


def bundle_state(model: NGPModel, grid: OccupancyGrid | None) -> dict[str, torch.Tensor]:
    """The bundle model's state under its state_dict names, in weights.bin's order: field, grid, actor.
    ``grid.occs`` only where the agent reads opacity (the viewer reads the occupied bits otherwise)."""
    field = model.field
    state = {"field.encoding.params": field.encoding_table()}  # (n_rows, F), level weights folded in
    state.update({f"field.density_mlp.{k}": v for k, v in field.density_mlp.state_dict().items()})
    state.update({f"field.color_mlp.{k}": v for k, v in field.color_mlp_folded().state_dict().items()})
    if grid is not None:
        state["grid.binary"] = grid.binary  # (resolution^3,) bool
        if model.agent is not None and model.agent.cfg.occupancy_state == "alpha":
            state["grid.occs"] = grid.occs  # (resolution^3,) in [0, 1]
    if model.agent is not None:
        state.update({f"agent.actor.{k}": v for k, v in model.agent.actor.state_dict().items()})
    return {k: v.detach() for k, v in state.items()}


def bins_of(cfg: ModelConfig) -> int:
    """Intervals per ray of the bundle's own sampler."""
    return getattr(cfg.sampler, cfg.sampler.kind).n_bins


def modes_of(cfg: ModelConfig) -> list[str]:
    """The viewer's sampler modes for a bundle of ``cfg``, its own first. A grid the agent never read
    (the paper's state, no gate) is no occupancy grid to compare with."""
    kind = cfg.sampler.kind
    if kind == "ppo":
        return ["ppo", "occupancy", "uniform"] if cfg.sampler.ppo.uses_grid else ["ppo", "uniform"]
    return ["occupancy", "uniform"] if kind == "occupancy" else ["uniform"]


def mode_config(cfg: ModelConfig, mode: str, early_termination: float) -> ModelConfig:
    """The bundle's model rendered with the viewer's sampler ``mode``: the same bins and the bundle's
    early termination, deterministic (no stratified jitter)."""
    s, n_bins = cfg.sampler, bins_of(cfg)
    grid = s.ppo.occupancy if s.kind == "ppo" else s.occupancy
    grid = dataclasses.replace(grid, n_bins=n_bins, early_termination=early_termination)
    if mode == "uniform":
        sampler = SamplerConfig(kind="uniform", uniform=UniformSamplerConfig(n_bins=n_bins, stratified=False))
    elif mode == "occupancy":
        sampler = SamplerConfig(kind="occupancy", occupancy=grid)
    else:
        sampler = SamplerConfig(kind="ppo", ppo=dataclasses.replace(s.ppo, early_termination=early_termination,
                                                                    occupancy=grid))
    return dataclasses.replace(cfg, sampler=sampler)


def load_bundle_state(model: Model, state: dict[str, torch.Tensor]) -> None:
    """``model.load_state_dict`` from a bundle's tensors. Every entry the model has must be there (but
    ``LEFT_OUT``); a grid's opacities default to its bits; a part the model lacks in this mode (the
    grid of a uniform model, the actor outside PPO mode) is skipped; any other name is an error."""
    own = model.state_dict()
    state = dict(state)
    if "grid.occs" in own and "grid.occs" not in state and "grid.binary" in state:
        state["grid.occs"] = state["grid.binary"].float()
    missing = [k for k in own if k not in state and not k.startswith(LEFT_OUT)]
    if missing:
        raise PPONeRFError(f"no tensor {missing[0]!r}, which a model of the manifest's config has")
    absent = {k.partition(".")[0] for k in state} - {k.partition(".")[0] for k in own}
    unknown = [k for k in state if k not in own and k.partition(".")[0] not in absent & {"grid", "agent"}]
    if unknown:
        raise PPONeRFError(f"tensor {unknown[0]!r} is not in a model of the manifest's config")
    for k, v in state.items():
        if k in own and own[k].shape != v.shape:
            raise PPONeRFError(f"tensor {k!r} is {list(v.shape)}, a model of the manifest's config has "
                               f"{list(own[k].shape)}")
    # a model on the meta device (a dry run that checks every size first) takes the tensors as they are
    meta = any(v.is_meta for v in own.values())
    try:
        model.load_state_dict({k: v for k, v in state.items() if k in own}, strict=False, assign=meta)
    except RuntimeError as e:  # a dtype that does not convert
        raise PPONeRFError(str(e).strip().splitlines()[-1].strip()) from None
