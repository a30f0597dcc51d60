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
from typing import Callable, NamedTuple, Optional

import torch
import torch.nn.functional as F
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
    """Stop the epochs early once an epoch's mean approximate KL per bit exceeds this (checked between
    epochs: one host sync each; 0 disables)."""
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


def normalized_advantages(adv: torch.Tensor, m: torch.Tensor, count: torch.Tensor, center: bool) -> torch.Tensor:
    """``adv`` over the standard deviation of its valid entries (``m`` (B, K) 1.0 where valid, ``count``
    their number; and, ``center``, minus their mean); unchanged with fewer than two valid entries.
    Masked sums of known size: no host sync."""
    mean = (adv * m).sum() / count.clamp_min(1.0)
    std = ((adv - mean).square().mul_(m).sum() / (count - 1).clamp_min(1.0)).sqrt()  # unbiased, as Tensor.std
    out = (adv - mean if center else adv) / (std + 1e-8)
    return torch.where(count > 1, out, adv)


class MinibatchLoss(NamedTuple):
    """The clipped-surrogate loss of one minibatch and what is logged of it, all () tensors."""

    loss: torch.Tensor
    policy_loss: torch.Tensor
    value_loss: torch.Tensor
    entropy: torch.Tensor
    approx_kl: torch.Tensor
    clipfrac: torch.Tensor


def ppo_loss(logits: torch.Tensor, values: torch.Tensor, bits: torch.Tensor, old_log_prob: torch.Tensor,
             adv: torch.Tensor, returns: torch.Tensor, m: torch.Tensor, cfg: PPOConfig) -> MinibatchLoss:
    """The plain loss, differentiable by autograd: per-bit clipped surrogate and entropy bonus over the
    valid bits (``m`` (B, K) 1.0 where valid), the critic's squared error; logits, bits, old_log_prob,
    adv (normalised already) (B, K); values, returns (B,). The reference of ``ppo_loss_grad``."""
    denom = m.sum().clamp_min(1.0)
    log_ratio = bernoulli_log_prob(logits, bits) - old_log_prob
    ratio = log_ratio.exp()
    pg1 = -adv * ratio
    pg2 = -adv * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)
    policy_loss = (torch.maximum(pg1, pg2) * m).sum() / denom
    entropy = (bernoulli_entropy(logits) * m).sum() / denom
    value_loss = 0.5 * torch.mean((values - returns) ** 2)
    loss = policy_loss - cfg.entropy_coef * entropy + cfg.value_coef * value_loss
    with torch.no_grad():
        # k3 estimator of KL(old || new) per bit (Schulman's "approximating KL divergence").
        approx_kl = (((ratio - 1) - log_ratio) * m).sum() / denom
        clipfrac = (((ratio - 1.0).abs() > cfg.clip).float() * m).sum() / denom
    return MinibatchLoss(loss, policy_loss, value_loss, entropy, approx_kl, clipfrac)


@torch.no_grad()
def ppo_loss_grad(logits: torch.Tensor, values: torch.Tensor, bits: torch.Tensor, old_log_prob: torch.Tensor,
                  adv: torch.Tensor, returns: torch.Tensor, m: torch.Tensor, cfg: PPOConfig,
                  count: Optional[torch.Tensor] = None) -> tuple[MinibatchLoss, torch.Tensor, torch.Tensor]:
    """``ppo_loss`` (without its graph) and its gradients with respect to the logits (B, K) and the
    values (B,), in closed form: about a third of the kernels of autograd's walk back through the
    loss (the backward then runs through the two networks alone; tests hold it equal to autograd).
    ``bits`` may be given as floats; ``count``: ``m.sum()`` where the caller has it.

    With s = sigmoid(l): log pi(b) = b l - softplus(l), so d log pi(b) / dl = b - s, and
    dH / dl = -l s (1 - s). The surrogate max(-A r, -A clip(r)) has slope -A in r wherever the
    unclipped branch is the larger or the two are equal (r inside the clip range), and 0 where the
    clipped branch is the larger."""
    w = m / (m.sum() if count is None else count).clamp_min(1.0)  # (B, K) each valid bit's share of the means
    s, sp = torch.sigmoid(logits), F.softplus(logits)
    b = bits.to(logits.dtype)
    log_ratio = b * logits - sp - old_log_prob
    ratio = log_ratio.exp()
    neg_adv = -adv
    pg1 = neg_adv * ratio
    pg2 = neg_adv * ratio.clamp(1.0 - cfg.clip, 1.0 + cfg.clip)
    policy_loss = (torch.maximum(pg1, pg2) * w).sum()
    entropy = ((sp - logits * s) * w).sum()
    err = values - returns
    value_loss = 0.5 * err.square().mean()
    loss = policy_loss - cfg.entropy_coef * entropy + cfg.value_coef * value_loss
    r1 = ratio - 1.0
    approx_kl = ((r1 - log_ratio) * w).sum()
    clipfrac = ((r1.abs() > cfg.clip) * w).sum()
    slope = neg_adv * (pg1 >= pg2)  # d surrogate / d r
    grad_logits = w * (slope * ratio * (b - s) + cfg.entropy_coef * logits * s * (1 - s))
    grad_values = err * (cfg.value_coef / values.shape[0])
    return MinibatchLoss(loss, policy_loss, value_loss, entropy, approx_kl, clipfrac), grad_logits, grad_values


STATS = ("policy_loss", "value_loss", "entropy", "approx_kl", "clipfrac")
"""What ``ppo_update`` reports per minibatch, as means over the minibatches it applied."""


def clip_grad_norms_(groups: list[list[nn.Parameter]], max_norm: float) -> torch.Tensor:
    """Each group's gradients scaled to a global norm of at most ``max_norm`` (``clip_grad_norm_``
    in five kernels a group); returns the largest group norm, () (nan or inf where any is not finite)."""
    norms = []
    for group in groups:
        grads = [p.grad for p in group if p.grad is not None]
        total = torch.linalg.vector_norm(torch.stack(torch._foreach_norm(grads)))
        torch._foreach_mul_(grads, (max_norm / (total + 1e-6)).clamp(max=1.0))
        norms.append(total)
    return norms[0] if len(norms) == 1 else torch.stack(norms).max()


def ppo_update(actor: Callable[[torch.Tensor], torch.Tensor], critic: Callable[[torch.Tensor], torch.Tensor],
               params: list[nn.Parameter], optimizer: torch.optim.Optimizer, batch: Rollout, cfg: PPOConfig,
               generator: Optional[torch.Generator] = None,
               critic_params: Optional[list[nn.Parameter]] = None) -> dict[str, torch.Tensor]:
    """Several epochs of clipped-surrogate updates over minibatches of rays. Returns diagnostics as
    0-dim tensors (the caller reads them when it logs).

    Host syncs: one per epoch after the first, for the KL stop (``cfg.target_kl``), and none per
    minibatch where the optimiser is a fused Adam: a non-finite minibatch (a NaN reward or state,
    which would poison Adam's moments) is then skipped on the device (``found_inf``); with another
    optimiser the skip reads the loss's finiteness. A minibatch without a decidable bit leaves the
    policy's terms at zero (its masked means are empty) and still trains the critic.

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
    n, dev = batch.states.shape[0], batch.states.device
    mb = max(1, n // cfg.minibatches)
    fused = _fused(optimizer)
    valid, bits = batch.valid.float(), batch.bits.float()  # (R, K), once for every minibatch
    sums = torch.zeros(len(STATS), device=dev)  # (5,) over the applied minibatches
    applied = torch.zeros((), device=dev)
    kl_before, applied_before = sums[3].clone(), applied.clone()
    tried = 0
    for epoch in range(cfg.epochs):
        if epoch > 0 and cfg.target_kl > 0:
            epoch_kl = (sums[3] - kl_before) / (applied - applied_before).clamp_min(1.0)
            if float(epoch_kl) > cfg.target_kl:  # the epoch's one host sync
                break  # the policy moved too far from the one that drew the actions
            kl_before, applied_before = sums[3].clone(), applied.clone()
        perm = torch.randperm(n, device=dev, generator=generator)
        for start in range(0, n, mb):
            idx = perm[start:start + mb]
            states, m = batch.states[idx], valid[idx]
            count, adv = m.sum(), batch.adv[idx]
            if cfg.normalize_advantages:
                adv = normalized_advantages(adv, m, count, cfg.center_advantages)
            logits, values = actor(states), critic(states)  # (B, K), (B,)
            terms, grad_logits, grad_values = ppo_loss_grad(logits, values, bits[idx], batch.old_log_prob[idx],
                                                            adv, batch.returns[idx], m, cfg, count)
            optimizer.zero_grad(set_to_none=True)
            tried += 1
            torch.autograd.backward([logits, values], [grad_logits, grad_values])
            grad_norm = clip_grad_norms_(groups, cfg.max_grad_norm)
            step_stats = torch.stack([terms.policy_loss, terms.value_loss, terms.entropy, terms.approx_kl,
                                      terms.clipfrac, terms.loss, grad_norm])
            ok = torch.isfinite(step_stats).all()
            if fused:
                optimizer.found_inf = (~ok).float()  # the fused step skips itself where this is 1
            elif not bool(ok):  # another optimiser cannot skip on the device: a sync per minibatch
                continue
            optimizer.step()
            sums += torch.where(ok, step_stats[:len(STATS)], 0.0)
            applied += ok
    if fused:
        optimizer.found_inf = None
    means = sums / applied.clamp_min(1.0)
    out = {f"ppo/{k}": means[i] for i, k in enumerate(STATS)}
    out["ppo/nonfinite_minibatches"] = tried - applied
    with torch.no_grad():
        y, v = batch.returns, batch.old_values
        var_y = torch.var(y)
        out["ppo/explained_variance"] = torch.where(var_y > 0, 1 - torch.var(y - v) / var_y,
                                                    torch.full_like(var_y, float("nan")))
    out["ppo/updates"] = applied
    return out


def _fused(optimizer: torch.optim.Optimizer) -> bool:
    """Whether the optimiser's step can skip itself on the device (a fused Adam reads ``found_inf``)."""
    return isinstance(optimizer, torch.optim.Adam) and bool(optimizer.defaults.get("fused"))
