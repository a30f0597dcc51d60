"""Image metrics with the field's conventions: PSNR on [0,1] floats, SSIM 11x11 Gaussian sigma 1.5 with
data_range=1.0 (torchmetrics), LPIPS with its network named (null and a reason where unavailable)."""

from __future__ import annotations

import math
from typing import Optional

import torch


def psnr_from_mse(mse: float) -> float:
    """PSNR in dB of a mean squared error on [0, 1] values (floored at 1e-12: 120 dB)."""
    return -10.0 * math.log10(max(mse, 1e-12))


def psnr(pred: torch.Tensor, target: torch.Tensor) -> float:
    """Per-image PSNR in dB; pred, target (H, W, 3) in [0, 1]."""
    return psnr_from_mse(float(torch.mean((pred.float() - target.float()) ** 2)))


def ssim(pred: torch.Tensor, target: torch.Tensor) -> float:
    from torchmetrics.functional.image import structural_similarity_index_measure

    p = pred.permute(2, 0, 1)[None].float()
    t = target.permute(2, 0, 1)[None].float()
    return float(structural_similarity_index_measure(p, t, gaussian_kernel=True, sigma=1.5, kernel_size=11,
                                                     data_range=1.0))


class LPIPS:
    """LPIPS through torchmetrics; `available` is False with a `reason` where it cannot load (no
    torchvision, no backbone weights offline)."""

    def __init__(self, net: str = "alex", device: Optional[torch.device] = None):
        self.net = net
        self.metric = None
        self.reason: Optional[str] = None
        try:
            from torchmetrics.image.lpip import LearnedPerceptualImagePatchSimilarity

            self.metric = LearnedPerceptualImagePatchSimilarity(net_type=net, normalize=True)
            if device is not None:
                self.metric = self.metric.to(device)
        except Exception as e:  # ImportError, a failed weight download, a broken torchvision...
            first = str(e).strip().splitlines()[0] if str(e).strip() else ""
            self.reason = f"LPIPS ({net}) unavailable: {type(e).__name__}: {first}"[:300]

    @property
    def available(self) -> bool:
        return self.metric is not None

    def __call__(self, pred: torch.Tensor, target: torch.Tensor) -> Optional[float]:
        if self.metric is None:
            return None
        dev = next(iter(self.metric.parameters()), torch.empty(0)).device
        p = pred.permute(2, 0, 1)[None].float().to(dev)
        t = target.permute(2, 0, 1)[None].float().to(dev)
        return float(self.metric(p, t))
