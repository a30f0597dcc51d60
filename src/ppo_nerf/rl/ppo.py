"""The PPO update for one-step episodes with many Bernoulli bits (Schulman et al. 2017).

Layout follows CleanRL's ppo.py: the whole update in one function, every diagnostic returned
under a namespaced name. Adapted to this problem:
- each ray is a one-step episode: no GAE, no discount; the return is the ray's reward;
- the ratio of a 192-bit joint action explodes (1.01^192 = 6.8), so the surrogate is clipped
  per bit, and the entropy bonus is the mean per-bit entropy;
- advantages come per bit (``adv`` of shape (R, K)): either the ray's R - V(s) broadcast to its
  bits, or exact per-bit counterfactuals (see counterfactual.py);
- ``valid`` marks the bits whose decision matters (an interval inside the box and, when the
  occupancy grid gates the policy, in an occupied cell); the others are left out of every mean.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable, Optional

import torch
from torch import nn

from ppo_nerf.rl.bernoulli import bernoulli_entropy, bernoulli_log_prob


@dataclass
class PPOConfig:
    """The clipped-surrogate update: clip range, epochs and minibatches, loss weights, KL stop."""

    clip: float = 0.2
    """Clip range of the per-bit probability ratio."""
    epochs: int = 4
    """Passes over each batch of rollout rays."""
    minibatches: int = 4
    """Minibatches per epoch."""
    entropy_coef: float = 0.01
    """Weight of the mean per-bit entropy bonus."""
    value_coef: float = 0.5
    """Weight of the value (critic) loss."""
    max_grad_norm: float = 0.5
    """Global gradient-norm clip of the policy and value networks."""
    normalize_advantages: bool = True
    """Scale advantages to unit standard deviation over the valid bits of each minibatch."""
    center_advantages: bool = False
    """Also subtract their mean (CleanRL does; with per-bit counterfactuals it would shift every
    bit's sign, so it is off by default)."""
    target_kl: float = 0.05
    """Stop the epochs early once the approximate KL per bit exceeds this (0 disables)."""
    normalize_returns: bool = False
    """Train the critic on the batch's returns standardised (zero mean, unit deviation), and take the
    ray-level advantage R - V(s) in those units: raw returns of -1000 * MSE are large enough for the
    value loss to swamp the policy's share of a shared gradient clip."""
    separate_clip: bool = False
    """Clip the actor's and the critic's gradient norms apart, each to ``max_grad_norm``, so the
    critic's gradient cannot shrink the actor's step."""


@dataclass
class Rollout:
    """A batch of one-step episodes (rays) for ``ppo_update``, every tensor on one device."""

    states: torch.Tensor  # (R, D) policy inputs
    bits: torch.Tensor  # (R, K) bool, the sampled action
    old_log_prob: torch.Tensor  # (R, K) per-bit log-probabilities when sampled
    valid: torch.Tensor  # (R, K) bool, bits whose decision counts
    adv: torch.Tensor  # (R, K) per-bit advantages
    returns: torch.Tensor  # (R,) the ray's reward (one-step return)
    old_values: torch.Tensor  # (R,)


def masked_mean(x: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
    m = mask.to(x.dtype)
    return (x * m).sum() / m.sum().clamp_min(1.0)


def ppo_update(actor: Callable[[torch.Tensor], torch.Tensor], critic: Callable[[torch.Tensor], torch.Tensor],
               params: list[nn.Parameter], optimizer: torch.optim.Optimizer, batch: Rollout, cfg: PPOConfig,
               generator: Optional[torch.Generator] = None,
               critic_params: Optional[list[nn.Parameter]] = None) -> dict[str, float]:
    """Several epochs of clipped-surrogate updates over minibatches of rays. Returns diagnostics.

    ``params`` are every parameter the optimiser steps; with ``cfg.separate_clip``, ``critic_params``
    (a subset of them) are clipped apart from the rest. ``generator`` draws the minibatches (default:
    torch's global generator); ranks that run the same update on the same gathered batch pass
    generators seeded alike, so they take the same steps."""
    if cfg.separate_clip:
        if not critic_params:
            raise ValueError("separate_clip needs the critic's parameters")
        ids = {id(p) for p in critic_params}
        groups = [[p for p in params if id(p) not in ids], list(critic_params)]
    else:
        groups = [params]
    n = batch.states.shape[0]
    mb = max(1, n // cfg.minibatches)
    stats = {"policy_loss": 0.0, "value_loss": 0.0, "entropy": 0.0, "approx_kl": 0.0, "clipfrac": 0.0}
    count = 0
    nonfinite = 0
    stop = False
    for _ in range(cfg.epochs):
        perm = torch.randperm(n, device=batch.states.device, generator=generator)
        for start in range(0, n, mb):
            idx = perm[start:start + mb]
            valid = batch.valid[idx]
            if not valid.any():
                continue
            logits = actor(batch.states[idx])  # (B, K)
            log_prob = bernoulli_log_prob(logits, batch.bits[idx])
            log_ratio = log_prob - batch.old_log_prob[idx]
            ratio = log_ratio.exp()
            adv = batch.adv[idx]
            if cfg.normalize_advantages:
                va = adv[valid]
                if cfg.center_advantages:
                    adv = adv - va.mean()
                adv = adv / (va.std() + 1e-8) if va.numel() > 1 else adv
            pg1 = -adv * ratio
            pg2 = -adv * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)
            policy_loss = masked_mean(torch.maximum(pg1, pg2), valid)
            entropy = masked_mean(bernoulli_entropy(logits), valid)
            values = critic(batch.states[idx])
            value_loss = 0.5 * torch.mean((values - batch.returns[idx]) ** 2)
            loss = policy_loss - cfg.entropy_coef * entropy + cfg.value_coef * value_loss
            optimizer.zero_grad(set_to_none=True)
            if not bool(torch.isfinite(loss)):
                nonfinite += 1  # a NaN reward or state: this minibatch would poison Adam's moments
                continue
            loss.backward()
            for group in groups:
                nn.utils.clip_grad_norm_(group, cfg.max_grad_norm)
            optimizer.step()
            with torch.no_grad():
                # k3 estimator of KL(old || new) per bit (Schulman's "approximating KL divergence").
                approx_kl = float(masked_mean((ratio - 1) - log_ratio, valid))
                clipfrac = float(masked_mean(((ratio - 1.0).abs() > cfg.clip).float(), valid))
            stats["policy_loss"] += float(policy_loss.detach())
            stats["value_loss"] += float(value_loss.detach())
            stats["entropy"] += float(entropy.detach())
            stats["approx_kl"] += approx_kl
            stats["clipfrac"] += clipfrac
            count += 1
            if cfg.target_kl > 0 and approx_kl > cfg.target_kl:
                stop = True
                break
        if stop:
            break
    out = {f"ppo/{k}": v / max(count, 1) for k, v in stats.items()}
    out["ppo/nonfinite_minibatches"] = float(nonfinite)
    with torch.no_grad():
        y, v = batch.returns, batch.old_values
        var_y = torch.var(y)
        out["ppo/explained_variance"] = float(1 - torch.var(y - v) / var_y) if var_y > 0 else float("nan")
    out["ppo/updates"] = count
    return out
