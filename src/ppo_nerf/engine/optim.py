"""The field's optimiser and its learning-rate schedule, in one place (nanoGPT's
``configure_optimizers`` and ``get_lr``).

The model says which parameters form which group (``Model.param_groups``: hash tables without
weight decay, MLPs with it); this module builds Adam over them and scales every group's rate by
one schedule. A learning sampler (PPO) keeps its own optimiser beside its networks.
"""

from __future__ import annotations

import functools
from typing import Any, Iterable

import torch

from ppo_nerf.configs import TrainConfig
from ppo_nerf.models import Model


@functools.lru_cache(maxsize=None)
def fused_adam_works(device_type: str, dtype: torch.dtype) -> bool:
    """Whether this torch has a fused Adam step for ``device_type`` and ``dtype``, found by trying
    one step on a one-element tensor (once per process and kind): the CPU's fused Adam came in
    torch 2.4, and README promises any torch >= 2.3. A torch without it raises when the optimiser
    is built or when it steps; either way the answer is no."""
    try:
        p = torch.nn.Parameter(torch.zeros(1, dtype=dtype, device=device_type))
        p.grad = torch.ones_like(p)
        torch.optim.Adam([p], lr=1e-3, fused=True).step()
        return True
    except (RuntimeError, TypeError, ValueError, NotImplementedError):
        return False


def adam(param_groups: Iterable[Any], lr: float = 1e-2, betas=(0.9, 0.99), **kwargs) -> torch.optim.Adam:
    """Adam with the fastest step measured on CPU and CUDA (docs/hash_grid.md has the timings).

    ``fused=True`` (one multi-threaded kernel over each tensor) is used where this torch has it for
    every parameter's device and dtype (``fused_adam_works``); otherwise the default (foreach) step.
    """
    groups = list(param_groups)
    params = [p for g in groups for p in (g["params"] if isinstance(g, dict) else [g])]
    fused_ok = all(p.dtype in (torch.float32, torch.float64, torch.float16, torch.bfloat16) for p in params)
    fused_ok = fused_ok and all(p.device.type in ("cpu", "cuda") for p in params)
    fused_ok = fused_ok and all(fused_adam_works(p.device.type, p.dtype) for p in params)
    if "fused" not in kwargs and "foreach" not in kwargs and fused_ok:
        kwargs["fused"] = True
    return torch.optim.Adam(groups, lr=lr, betas=betas, **kwargs)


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
