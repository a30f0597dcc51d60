"""The heat maps eval writes beside each render (error and samples per pixel), and their inverse.

The scales are constants that the encoder (eval) and the decoder (bench's figures) both import:
a figure that reads a map back with another scale would be silently wrong.
"""

from __future__ import annotations

from typing import Optional

import numpy as np

SAMPLES_VMAX = 64.0
"""Samples-per-pixel maps span 0..64 samples (black -> red -> yellow -> white); more saturates."""
ERROR_VMAX = 0.25
"""Error maps span a mean absolute error of 0..0.25 over the three channels the same way."""


def heat_map(values: np.ndarray, vmax: Optional[float] = None) -> np.ndarray:
    """A (H, W) array as an RGB heat map (black -> red -> yellow -> white), uint8 (H, W, 3).

    The three channels ramp one after another, so R + G + B = 3 * 255 * u: ``decode_heat_map``
    recovers the value from the sum."""
    vmax = float(values.max()) if vmax is None else vmax
    u = np.clip(values / max(vmax, 1e-9), 0.0, 1.0)
    rgb = np.stack([np.clip(3 * u, 0, 1), np.clip(3 * u - 1, 0, 1), np.clip(3 * u - 2, 0, 1)], -1)
    return (rgb * 255 + 0.5).astype(np.uint8)


def decode_heat_map(rgb: np.ndarray, vmax: float) -> np.ndarray:
    """Inverse of ``heat_map`` (to its 8-bit rounding): (H, W, 3 or 4) uint8 -> (H, W) values."""
    a = np.asarray(rgb)[..., :3].astype(np.float64)
    return a.sum(-1) / (3 * 255.0) * vmax
