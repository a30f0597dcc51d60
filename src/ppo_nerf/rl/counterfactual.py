"""Exact per-interval counterfactual rewards by re-compositing.

Given the field evaluated once at every interval of a ray (no gradient), the colour of any mask
is a cheap re-composite. For the sampled mask m and each interval i we compute the reward of m
with bit i flipped, so each bit's advantage is R(m) - R(m with bit i flipped): exact credit
assignment for 192 decisions from one evaluation (a per-bit counterfactual baseline, in the
spirit of COMA, Foerster et al. 2018).

With a_j = m_j * alpha_j, the composite is C = F_i + T_i * G_i for every i, where
F_i = sum_{j<i} T_j a_j c_j (front), T_i = prod_{j<i} (1 - a_j) and G_i = a_i c_i + (1 - a_i) G_{i+1},
G_K = background (the back, normalised by its transmittance). Setting bit i to v gives
C_i(v) = F_i + T_i * (v alpha_i c_i + (1 - v alpha_i) G_{i+1}).
"""

from __future__ import annotations

from typing import Callable

import torch

from ppo_nerf.rendering import composite_dense, transmittance_dense

RewardFn = Callable[[torch.Tensor, torch.Tensor], torch.Tensor]  # (mse, s_ratio) -> reward


def composite_from_each(one_minus: torch.Tensor, emitted: torch.Tensor, background: torch.Tensor) -> torch.Tensor:
    """G_i = emitted_i + one_minus_i * G_{i+1}, G_K = background, for every i at once: the composite
    of the intervals from i on, (R, K, 3) from one_minus (R, K), emitted (R, K, 3), background (R, 3).

    The recurrence is an affine map per interval, g -> one_minus_i * g + emitted_i, and maps compose
    associatively, so a scan from the back (Hillis and Steele) takes log2(K) whole-tensor steps
    instead of K per-interval ones: 8 rounds of kernels for 192 intervals, not 192, and only
    products of (1 - alpha), no division by a transmittance that can reach zero."""
    a, b = one_minus, emitted  # after the round of span d, (a_i, b_i) is the map of intervals i..i+2d-1
    d, k = 1, one_minus.shape[1]
    while d < k:
        b = torch.cat([b[:, :-d] + a[:, :-d, None] * b[:, d:], b[:, -d:]], 1)
        a = torch.cat([a[:, :-d] * a[:, d:], a[:, -d:]], 1)
        d *= 2
    return a[..., None] * background[:, None] + b


def flip_rewards(alphas: torch.Tensor, rgbs: torch.Tensor, mask: torch.Tensor, background: torch.Tensor,
                 target: torch.Tensor, reward_fn: RewardFn, n_bins: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Reward of the mask and of every single-bit flip.

    alphas (R, K) = 1 - exp(-sigma * delta) of every interval, rgbs (R, K, 3), mask (R, K) bool,
    background, target (R, 3); S_ratio = (number of sampled bits) / n_bins.
    Returns reward (R,) and flipped_reward (R, K).
    """
    r = alphas.shape[0]
    m = mask.to(alphas.dtype)
    a = alphas * m  # (R, K)
    one_minus = 1.0 - a
    trans = transmittance_dense(a)  # T_i (R, K)
    front = torch.cumsum(torch.cat([torch.zeros_like(rgbs[:, :1]), (trans * a)[:, :-1, None] * rgbs[:, :-1]], 1), 1)
    g = composite_from_each(one_minus, a[..., None] * rgbs, background.expand(r, 3))  # G_i (R, K, 3)
    back = torch.cat([g[:, 1:], background.expand(r, 3)[:, None]], 1)  # G_{i+1}, G_K = background
    colour = g[:, 0]  # G_0 = the mask's composite, (R, 3)
    flipped = 1.0 - m  # (R, K) the other value of each bit
    fa = (flipped * alphas)[..., None]
    c_flip = front + trans[..., None] * (fa * rgbs + (1.0 - fa) * back)  # (R, K, 3)
    s = m.sum(1) / n_bins  # (R,)
    s_flip = s[:, None] + (flipped - m) / n_bins  # (R, K)
    reward = reward_fn(((colour - target) ** 2).mean(-1), s)
    reward_flip = reward_fn(((c_flip - target[:, None]) ** 2).mean(-1), s_flip)
    return reward, reward_flip


def flip_rewards_reference(alphas, rgbs, mask, background, target, reward_fn, n_bins):
    """Brute force: re-composite every flipped mask (for tests)."""
    reward = reward_fn(((composite_dense(alphas * mask, rgbs, background) - target) ** 2).mean(-1),
                       mask.float().sum(1) / n_bins)
    out = torch.empty_like(alphas)
    for i in range(alphas.shape[1]):
        m2 = mask.clone()
        m2[:, i] = ~m2[:, i]
        c = composite_dense(alphas * m2, rgbs, background)
        out[:, i] = reward_fn(((c - target) ** 2).mean(-1), m2.float().sum(1) / n_bins)
    return reward, out
