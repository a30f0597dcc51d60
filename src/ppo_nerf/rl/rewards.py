"""Rewards of the sampling agent, per ray.

``paper`` is Eq. 1 of PPO-NeRF exactly:
    R_v = alpha * round(-MSE(C_gt, C_hat), 3),  S = (1/192) sum_i m_i,  R = R_v + beta * R_v * S.
Two properties worth knowing: the rounding makes R_v = 0 for every ray with MSE < 5e-4, so a
well-rendered ray feels no pressure to skip; and since the cost term is proportional to R_v, an
all-skip and an all-sample mask both score 0 wherever the background alone is right.

``additive`` gives every sampled interval a real cost everywhere, with no rounding:
    R = -alpha * MSE - cost * S.
"""

from __future__ import annotations

from typing import Literal

import torch


def paper_reward(mse: torch.Tensor, s_ratio: torch.Tensor, alpha: float = 1000.0, beta: float = 10.0,
                 cost: float = 0.0) -> torch.Tensor:
    """Eq. 1. mse, s_ratio: (...,) -> (...,). `cost` is unused (same signature as the others)."""
    r_v = alpha * torch.round(-mse, decimals=3)
    return r_v + beta * r_v * s_ratio


def additive_reward(mse: torch.Tensor, s_ratio: torch.Tensor, alpha: float = 1000.0, beta: float = 10.0,
                    cost: float = 10.0) -> torch.Tensor:
    """-alpha * MSE - cost * S: a sampled interval always costs cost/192, a skipped one saves it."""
    return -alpha * mse - cost * s_ratio


Reward = Literal["paper", "additive"]
"""``PPOSamplerConfig.reward``'s choices: the keys of ``REWARDS``."""
REWARDS = {"paper": paper_reward, "additive": additive_reward}
