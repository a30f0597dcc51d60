"""Independent Bernoulli decisions from logits: one bit per interval.

Written out in log-sigmoid form so that a logit of +-30 stays finite (torch.distributions
clamps probabilities instead); tests hold it equal to torch.distributions.Bernoulli.
"""

from __future__ import annotations

import torch
import torch.nn.functional as F


def bernoulli_log_prob(logits: torch.Tensor, bits: torch.Tensor) -> torch.Tensor:
    """log p(bits | logits) per bit, same shape as logits."""
    return -F.binary_cross_entropy_with_logits(logits, bits.to(logits.dtype), reduction="none")


def bernoulli_entropy(logits: torch.Tensor) -> torch.Tensor:
    """Entropy per bit (nats): H = softplus(l) - l * sigmoid(l)."""
    return F.softplus(logits) - logits * torch.sigmoid(logits)


def bernoulli_sample(logits: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
    u = torch.rand(logits.shape, device=logits.device, generator=generator)
    return u < torch.sigmoid(logits)
