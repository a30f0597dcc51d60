"""Real spherical harmonics direction encoding, as in instant-ngp / tiny-cuda-nn.

``sh_encode(d, degree=4)`` maps unit directions (N, 3) to the (N, degree^2) real SH basis
(degree 4 = bands l = 0..3 = 16 coefficients). The constants and signs are tcnn's
(``SphericalHarmonics`` encoding), which take x, y, z of the *unit* direction (tcnn maps its
[0, 1] input to [-1, 1] first; here the input already is the unit direction). The basis is
orthonormal on the sphere: integral of Y_i Y_j dOmega = delta_ij.
"""

from __future__ import annotations

import torch


def sh_encode(d: torch.Tensor, degree: int = 4) -> torch.Tensor:
    """Unit directions (..., 3) -> real SH (..., degree^2), degree in 1..4."""
    if not 1 <= degree <= 4:
        raise ValueError(f"SH degree must be in 1..4, got {degree}")
    x, y, z = d[..., 0], d[..., 1], d[..., 2]
    out = [torch.full_like(x, 0.28209479177387814)]  # l = 0
    if degree > 1:  # l = 1
        out += [-0.48860251190291987 * y, 0.48860251190291987 * z, -0.48860251190291987 * x]
    if degree > 2:  # l = 2
        x2, y2, z2 = x * x, y * y, z * z
        xy, yz, xz = x * y, y * z, x * z
        out += [
            1.0925484305920792 * xy,
            -1.0925484305920792 * yz,
            0.94617469575755997 * z2 - 0.31539156525251999,
            -1.0925484305920792 * xz,
            0.54627421529603959 * (x2 - y2),
        ]
    if degree > 3:  # l = 3
        out += [
            0.59004358992664352 * y * (y2 - 3.0 * x2),
            2.8906114426405538 * xy * z,
            0.45704579946446572 * y * (1.0 - 5.0 * z2),
            0.3731763325901154 * z * (5.0 * z2 - 3.0),
            0.45704579946446572 * x * (1.0 - 5.0 * z2),
            1.4453057213202769 * z * (x2 - y2),
            0.59004358992664352 * x * (3.0 * y2 - x2),
        ]
    return torch.stack(out, dim=-1)


class SHEncoding(torch.nn.Module):
    """Module wrapper of ``sh_encode``; ``out_dim = degree^2``."""

    def __init__(self, degree: int = 4):
        super().__init__()
        if not 1 <= degree <= 4:
            raise ValueError(f"SH degree must be in 1..4, got {degree}")
        self.degree = degree
        self.out_dim = degree * degree

    def forward(self, directions: torch.Tensor) -> torch.Tensor:
        """directions (N, 3), unit length -> (N, degree^2)."""
        return sh_encode(directions, self.degree)
