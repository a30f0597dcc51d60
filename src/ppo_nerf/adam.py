"""Adam with the fastest step this torch has, for the field's optimiser (engine/optim.py) and the PPO
agent's (samplers/ppo_agent.py): one home for the choice of step.

A fused step matters twice: it is the fastest on CPU and CUDA (docs/hash_grid.md has the timings), and
it reads ``found_inf``, so a step with non-finite gradients is skipped on the device, with no host
sync (rl/ppo.py)."""

from __future__ import annotations

import functools
from typing import Any, Iterable

import torch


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


