"""NeRF positional (Fourier) encoding (Mildenhall et al. 2020, Eq. 4).

gamma(p) = (p, sin(2^0 pi p), cos(2^0 pi p), ..., sin(2^(L-1) pi p), cos(2^(L-1) pi p)),
applied per coordinate. Output layout for input (..., D): ``[p (D)]`` if ``include_input``,
then for each k < L: ``sin(2^k pi p) (D)``, ``cos(2^k pi p) (D)``. So the output dim is
``D * (1 + 2L)`` with the input (``D * 2L`` without).
"""

from __future__ import annotations

import math

import torch


def frequency_encode(x: torch.Tensor, n_frequencies: int, include_input: bool = True) -> torch.Tensor:
    """x (..., D) -> (..., D * (include_input + 2 * n_frequencies))."""
    freqs = (2.0 ** torch.arange(n_frequencies, dtype=x.dtype, device=x.device)) * math.pi  # (L,)
    angles = x[..., None, :] * freqs[:, None]  # (..., L, D)
    sincos = torch.stack([torch.sin(angles), torch.cos(angles)], dim=-2)  # (..., L, 2, D)
    parts = sincos.flatten(-3)  # (..., L * 2 * D)
    return torch.cat([x, parts], dim=-1) if include_input else parts


class FrequencyEncoding(torch.nn.Module):
    """Module wrapper of ``frequency_encode``; ``out_dim = in_dim * (include_input + 2L)``."""

    def __init__(self, n_frequencies: int, in_dim: int = 3, include_input: bool = True):
        super().__init__()
        self.n_frequencies = n_frequencies
        self.in_dim = in_dim
        self.include_input = include_input
        self.out_dim = in_dim * (int(include_input) + 2 * n_frequencies)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        """x (..., in_dim) -> (..., out_dim)."""
        return frequency_encode(x, self.n_frequencies, self.include_input)
