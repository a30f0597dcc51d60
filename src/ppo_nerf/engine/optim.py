"""The field's optimiser and its learning-rate schedule, in one place (nanoGPT's
``configure_optimizers`` and ``get_lr``).

The model says which parameters form which group (``Model.param_groups``: hash tables without
weight decay, MLPs with it); this module builds Adam over them and scales every group's rate by
one schedule. A learning sampler (PPO) keeps its own optimiser beside its networks.
"""

from __future__ import annotations

import torch

from ppo_nerf.adam import adam
from ppo_nerf.configs import TrainConfig
from ppo_nerf.models import Model


def make_optimizer(model: Model, tc: TrainConfig) -> torch.optim.Adam:
    """Adam over the model's groups, every group starting at ``tc.lr`` (Instant-NGP: 1e-2, eps 1e-15)."""
    groups = model.param_groups(tc.lr, tc.adam_eps, tc.weight_decay_mlp)
    opt = adam(groups, lr=tc.lr, betas=tuple(tc.adam_betas))
    for g in opt.param_groups:
        g["initial_lr"] = g["lr"]
    return opt


def budget_progress(step: int, elapsed: float, tc: TrainConfig) -> float:
    """How much of the run's budget is spent, in [0, 1]: whichever of steps or time runs out first."""
    progress = step / tc.max_steps
    if tc.max_time:
        progress = max(progress, elapsed / tc.max_time)
    return min(progress, 1.0)


def lr_scale(step: int, progress: float, tc: TrainConfig) -> float:
    """The schedule: exponential decay from 1 to ``tc.lr_final_factor`` over the budget, after a
    100-step linear warm-up from 0.1 (large early steps on fresh hash tables overshoot)."""
    return tc.lr_final_factor ** progress * min(1.0, 0.1 + 0.9 * step / 100)


def set_lr(optimizer: torch.optim.Optimizer, scale: float) -> None:
    """Every group's rate to its initial rate times ``scale``."""
    for g in optimizer.param_groups:
        g["lr"] = g["initial_lr"] * scale
