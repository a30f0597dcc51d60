"""8-bit tensors of the compact bundle (``ppo-nerf export --precision q8``): the quantizer and its one
reference dequantizer, used by export and by the PyTorch reference (``web.bundle``) alike.

A quantized tensor of shape (n_rows, ...) is stored as int8 ``q`` plus float32 scales, one per block of
``block_rows`` rows, and decodes as

    value[r, ...] = float16(float32(q[r, ...]) * scale[r // block_rows])

(the product rounded to float32, then round-to-nearest-even to float16: the float16 values the viewer
uploads). The quantizer is symmetric, q in [-qmax, qmax], so 0 decodes to exactly 0: hash-table rows
that training never reached keep their initial +-1e-4 and become runs of zero bytes, which gzip all
but removes. ``web/static/loader.js`` implements the same rule bit for bit. The manifest records it per
tensor: ``"quant": {"scheme": "int8-block", "scale": NAME, "block_rows": B, "bits": b}``.
"""

from __future__ import annotations

import math
from typing import Sequence

import numpy as np

SCHEME = "int8-block"
DECODE = "float16(float32(q) * scale[row // block_rows]), round to nearest even"


def _qmax(bits: int) -> int:
    if not 2 <= bits <= 8:
        raise ValueError(f"bits must be in [2, 8], got {bits}")
    return (1 << (bits - 1)) - 1


def n_blocks(n_rows: int, block_rows: int) -> int:
    return max(1, math.ceil(n_rows / block_rows))


def _row_absmax(x: np.ndarray) -> np.ndarray:
    return np.abs(x.reshape(x.shape[0], -1)).max(axis=1) if x.size else np.zeros(x.shape[0], np.float32)


def block_scales(x: np.ndarray, block_rows: int, bits: int = 8) -> np.ndarray:
    """float32 scale per block of rows: the block's largest magnitude / qmax."""
    absmax = _row_absmax(np.asarray(x, np.float32))
    pad = n_blocks(len(absmax), block_rows) * block_rows - len(absmax)
    per_block = np.pad(absmax, (0, pad)).reshape(-1, block_rows).max(axis=1)
    return (per_block / _qmax(bits)).astype(np.float32)


def level_scales(x: np.ndarray, offsets: Sequence[int], sizes: Sequence[int], block_rows: int,
                 bits: int = 8) -> np.ndarray:
    """float32 scale per block of rows from each hash-grid level's largest magnitude (a block that straddles
    two levels takes the larger): one step size over a level, so its untrained rows round to zero."""
    absmax = _row_absmax(np.asarray(x, np.float32))
    per_row = np.empty_like(absmax)
    for off, size in zip(offsets, sizes):
        per_row[off:off + size] = absmax[off:off + size].max() if size else 0.0
    return block_scales(per_row[:, None], block_rows, bits)


def quantize(x: np.ndarray, scales: np.ndarray, block_rows: int, bits: int = 8) -> np.ndarray:
    """int8 q = round(x / scale of its row's block), clamped to [-qmax, qmax]; a zero scale gives q = 0."""
    x = np.asarray(x, np.float32)
    s = np.repeat(np.asarray(scales, np.float32), block_rows)[: x.shape[0]].reshape((-1,) + (1,) * (x.ndim - 1))
    safe = np.where(s > 0, s, np.float32(1.0))
    q = np.rint(x / safe) * (s > 0)
    qmax = _qmax(bits)
    return np.clip(q, -qmax, qmax).astype(np.int8)


def dequantize(q: np.ndarray, scales: np.ndarray, block_rows: int) -> np.ndarray:
    """The reference decode: float16(float32(q) * scale[row // block_rows])."""
    q = np.asarray(q)
    if q.dtype != np.int8:
        raise ValueError(f"quantized tensors are int8, got {q.dtype}")
    s = np.repeat(np.asarray(scales, np.float32), block_rows)[: q.shape[0]]
    if len(s) != q.shape[0]:
        raise ValueError(f"{len(scales)} scales of {block_rows} rows do not cover {q.shape[0]} rows")
    return (q.astype(np.float32) * s.reshape((-1,) + (1,) * (q.ndim - 1))).astype(np.float16)
