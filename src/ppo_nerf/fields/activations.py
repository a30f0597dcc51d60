"""Numerically safe activations for densities."""

import torch


class _TruncExp(torch.autograd.Function):
    """exp(x) whose gradient uses exp(clamp(x)), so a large pre-activation cannot make an inf gradient
    (the trick of torch-ngp / nerfacc)."""

    @staticmethod
    def forward(ctx, x):
        ctx.save_for_backward(x)
        return torch.exp(x.clamp(max=15.0))

    @staticmethod
    def backward(ctx, grad):
        (x,) = ctx.saved_tensors
        return grad * torch.exp(x.clamp(-15.0, 15.0))


def trunc_exp(x: torch.Tensor) -> torch.Tensor:
    return _TruncExp.apply(x)
