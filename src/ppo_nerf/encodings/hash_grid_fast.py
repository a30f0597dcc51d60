"""Fast training path of the hash encoding: one autograd node, one table gradient.

The eager reference gathers the table 8 * L times through autograd, so its backward builds
128 dense, table-sized gradients and sums them. Here a custom ``torch.autograd.Function``
does the whole encoding as one op:

- ``torch`` backend (any device): one flat (N, L, 8) index tensor into the flat table, one
  ``index_select`` gather, weights (N, L, 8); the backward is ONE ``index_add_`` into one
  zero table gradient.
- ``cpp`` backend (CPU): a JIT-built C++ extension (``csrc/hash_grid.cpp``) fuses
  index + weight + gather + interpolate in the forward and recomputes the corners in the
  backward to scatter-add straight into the gradient; threads own whole levels, so the
  scatter needs no atomics and is deterministic. Nothing (N, L, 8)-sized is materialised.
  In float32 it computes the corners of 8 points at once (vector lanes; built with -march=native).

Both give the reference's values up to float rounding (see ``hash_grid_reference``).
The gradient w.r.t. ``x`` is supported on both backends (computed with torch ops in the
backward, only when ``x`` requires grad).

``load_extension()`` builds the extension once per source (``ppo_nerf.native``: the build is named
after a hash of the source, the flags and the torch version). If no compiler/ninja exists or the
build fails it logs a warning and returns None, and callers fall back to the torch backend.
Importing this module never builds anything.
"""

from __future__ import annotations

import os
from typing import Any

import torch

from ppo_nerf import native

from .hash_grid_reference import PRIMES, GridLayout

EXTENSION = native.Extension("hash_grid", os.path.join(os.path.dirname(__file__), "csrc", "hash_grid.cpp"),
                             ("-march=native",))
"""The C++ kernels, built by the first CPU forward that wants them (``HashGridEncoding.backend_for``)."""


def load_extension(verbose: bool = False) -> Any:
    """The compiled C++ extension, or None where it cannot be built (reason: ``extension_error()``)."""
    return EXTENSION.load(verbose)


def extension_error() -> str | None:
    """Why the C++ extension is unavailable (None if it loaded or was never tried)."""
    return EXTENSION.error


class LayoutTensors:
    """Per-level constants of a layout as tensors on one device (cached per device)."""

    def __init__(self, layout: GridLayout, device: torch.device):
        self.layout = layout
        L, k = layout.n_levels, layout.n_dense
        res = torch.tensor(layout.resolutions, dtype=torch.int64)
        self.res_long = res.to(device)
        self.offsets = torch.tensor(layout.offsets, dtype=torch.int64, device=device)
        # per-axis multipliers: dense (1, R+1, (R+1)^2), hashed (primes)
        mult = torch.empty(L, 3, dtype=torch.int64)
        for level in range(L):
            if layout.dense[level]:
                s = layout.resolutions[level] + 1
                mult[level] = torch.tensor([1, s, s * s])
            else:
                mult[level] = torch.tensor(PRIMES)
        self.mult = mult.to(device)
        self.n_dense = k
        # (L, 5) [res, offset, size, T, dense] for the C++ extension (CPU)
        self.meta = torch.stack(
            [
                res,
                torch.tensor(layout.offsets),
                torch.tensor(layout.sizes),
                torch.full((L,), layout.hashmap_size),
                torch.tensor(layout.dense).long(),
            ],
            dim=1,
        ).contiguous()
        self._res_float: dict[torch.dtype, torch.Tensor] = {}

    def res_float(self, dtype: torch.dtype) -> torch.Tensor:
        if dtype not in self._res_float:
            self._res_float[dtype] = self.res_long.to(dtype)
        return self._res_float[dtype]


def _corner_frac(x: torch.Tensor, lt: LayoutTensors) -> tuple[torch.Tensor, torch.Tensor]:
    """Lower corner (N, L, 3) int64 and fraction (N, L, 3), as in the reference."""
    res = lt.res_float(x.dtype)[None, :, None]  # (1, L, 1)
    pos = x.clamp(0.0, 1.0)[:, None, :] * res  # (N, L, 3)
    corner = torch.minimum(torch.floor(pos), res - 1.0)
    frac = pos - corner
    return corner.long(), frac


def corner_indices(corner: torch.Tensor, lt: LayoutTensors) -> torch.Tensor:
    """Flat table rows of the 8 corners, (N, L, 8) int64; corner c has bits (x, y, z).

    Per-axis terms are computed on the small (N, L, 2, 3) tensor (dense: offset folded into
    x; hashed: the mod-T mask, which distributes over xor); the full (N, L, 8) tensor is
    written once by the final add/xor and, for hashed levels, once more by the offset add.
    """
    n, L = corner.shape[0], lt.layout.n_levels
    axis = torch.stack([corner, corner + 1], dim=2) * lt.mult[None, :, None, :]  # (N, L, 2, 3)
    k = lt.n_dense
    idx = torch.empty(n, L, 2, 2, 2, dtype=torch.int64, device=corner.device)  # (N, L, z, y, x)
    if k > 0:  # dense levels (a prefix): offset + x + y s + z s^2
        d = axis[:, :k]
        ax = d[..., 0] + lt.offsets[None, :k, None]
        torch.add(d[..., 2, None, None] + d[..., 1][:, :, None, :, None], ax[:, :, None, None, :], out=idx[:, :k])
    if k < L:  # hashed levels: offset + ((x p0) ^ (y p1) ^ (z p2)) mod T
        h = axis[:, k:] & (lt.layout.hashmap_size - 1)
        torch.bitwise_xor(h[..., 2, None, None] ^ h[..., 1][:, :, None, :, None], h[..., 0][:, :, None, None, :], out=idx[:, k:])
        idx[:, k:] += lt.offsets[None, k:, None, None, None]
    return idx.view(n, L, 8)


def corner_weights(frac: torch.Tensor) -> torch.Tensor:
    """Trilinear weights (N, L, 8), same product order as the reference (x * y * z)."""
    one = 1.0 - frac
    wx = torch.stack([one[..., 0], frac[..., 0]], dim=-1)  # (N, L, 2)
    wy = torch.stack([one[..., 1], frac[..., 1]], dim=-1)
    wz = torch.stack([one[..., 2], frac[..., 2]], dim=-1)
    w = wx[:, :, None, None, :] * wy[:, :, None, :, None] * wz[:, :, :, None, None]  # (N, L, 2z, 2y, 2x)
    return w.reshape(frac.shape[0], frac.shape[1], 8)


def _grad_x(x: torch.Tensor, table: torch.Tensor, grad_out: torch.Tensor, lt: LayoutTensors) -> torch.Tensor:
    """dL/dx (N, 3): sum over levels and corners of (g . feat) * dw/dfrac * N_l (0 outside [0, 1])."""
    n, L, F = x.shape[0], lt.layout.n_levels, lt.layout.n_features
    corner, frac = _corner_frac(x, lt)
    idx = corner_indices(corner, lt)  # (N, L, 8)
    feats = table.index_select(0, idx.reshape(-1)).view(n, L, 8, F)
    gf = (feats * grad_out.view(n, L, 1, F)).sum(-1)  # (N, L, 8)
    one = 1.0 - frac
    bits = torch.tensor([[(c >> a) & 1 for a in range(3)] for c in range(8)], device=x.device, dtype=torch.bool)
    grads = []
    for a in range(3):
        dw = torch.ones_like(gf)
        for b in range(3):
            if b == a:
                sign = torch.where(bits[:, b], 1.0, -1.0).to(x.dtype)  # (8,)
                dw = dw * sign
            else:
                dw = dw * torch.where(bits[:, b], frac[..., b, None], one[..., b, None])
        grads.append((gf * dw).sum(-1))  # (N, L)
    g = torch.stack(grads, dim=-1) * lt.res_float(x.dtype)[None, :, None]  # (N, L, 3)
    g = g.sum(1)
    inside = (x >= 0.0) & (x <= 1.0)
    return torch.where(inside, g, torch.zeros_like(g))


class HashGridFunction(torch.autograd.Function):
    """encode(x, table) -> (N, L*F); ``backend`` is "torch" or "cpp"."""

    @staticmethod
    def forward(ctx, x, table, lt: LayoutTensors, backend: str):  # type: ignore[override]
        n, L, F = x.shape[0], lt.layout.n_levels, lt.layout.n_features
        x = x.to(table.dtype).contiguous()
        ctx.lt, ctx.backend = lt, backend
        ctx.n_rows = table.shape[0]
        if backend == "cpp":
            out = EXTENSION.module.forward(x, table.contiguous(), lt.meta)
            idx = w = None
        else:
            corner, frac = _corner_frac(x, lt)
            idx = corner_indices(corner, lt).view(-1)  # (N*L*8,)
            w = corner_weights(frac)  # (N, L, 8)
            feats = table.index_select(0, idx).view(n, L, 8, F)
            out = (feats * w[..., None]).sum(2).reshape(n, L * F)
        ctx.save_for_backward(x, table if ctx.needs_input_grad[0] else None, idx, w)
        return out

    @staticmethod
    def backward(ctx, grad_out):  # type: ignore[override]
        x, table, idx, w = ctx.saved_tensors
        lt: LayoutTensors = ctx.lt
        n, L, F = x.shape[0], lt.layout.n_levels, lt.layout.n_features
        grad_out = grad_out.contiguous()
        grad_x = grad_table = None
        if ctx.needs_input_grad[1]:
            if ctx.backend == "cpp":
                grad_table = EXTENSION.module.backward(x, grad_out, lt.meta, ctx.n_rows, F)
            else:
                rows = w[..., None] * grad_out.view(n, L, 1, F)  # (N, L, 8, F)
                grad_table = torch.zeros(ctx.n_rows, F, dtype=grad_out.dtype, device=grad_out.device)
                if grad_out.device.type == "cpu":
                    # CPU index_add_ over 2-D rows is slow; a flat 1-D scatter_add_ is ~3x faster
                    flat = (idx.view(-1, 1) * F + torch.arange(F, device=idx.device)).view(-1)
                    grad_table.view(-1).scatter_add_(0, flat, rows.reshape(-1))
                else:
                    grad_table.index_add_(0, idx, rows.view(-1, F))
        if ctx.needs_input_grad[0]:
            grad_x = _grad_x(x, table, grad_out, lt)
        return grad_x, grad_table, None, None


def fast_encode(x: torch.Tensor, table: torch.Tensor, lt: LayoutTensors, backend: str = "torch") -> torch.Tensor:
    """Encode ``x`` (N, 3) with ``table`` (rows, F) through the fast autograd Function."""
    if backend == "cpp" and (EXTENSION.module is None or x.device.type != "cpu" or table.device.type != "cpu"):
        backend = "torch"
    return HashGridFunction.apply(x, table, lt, backend)
