"""The field's tiny MLPs as ONE autograd node each, in fp32 or bf16: the CPU fast path.

An ``nn.Sequential`` of Linear/ReLU layers under autograd (and autocast, for bf16) runs, per
layer, a matmul, a bias add, a ReLU and, in bf16, casts of the weights and activations; its
backward adds a ReLU mask pass and a bias-gradient sum. At widths of 64 the matmuls are cheap
(in bf16 on AMX, about a millisecond for 2^16 points) and those elementwise passes over
(N, 64) activations are most of the time. Here (tiny-cuda-nn's idea, on the CPU):

- forward: each layer is one oneDNN ``linear + bias + ReLU`` (``mkldnn._linear_pointwise``),
  computed in the compute dtype throughout, saving only each layer's (post-ReLU) output;
- backward: per layer one matmul for the weight gradient, one for the input gradient, one
  fused ReLU mask (``threshold_backward`` on the saved output), one bias sum accumulated in fp32.

The master weights stay fp32 (their gradients are returned fp32); only the compute is bf16.
Where oneDNN is missing or on another device, ``addmm`` + in-place ReLU does the same maths.

In fp32 on the CPU a C++ kernel of our own (``csrc/mlp.cpp``, kernel "cpp") goes further: each
thread takes a tile of 96 points through every layer, forward and backward, while the tile sits in
cache, so the (N, 64) passes between layers never reach memory (1.6-1.7x the oneDNN node for both
field MLPs' forward + backward on 2^16 points: docs/hash_grid.md). Kernel "auto" takes it where it
builds, for fp32 on the CPU, and the oneDNN node everywhere else.

The plain reference is the ``nn.Sequential`` itself (``mlp.mlp``); tests hold all three equal.
"""

from __future__ import annotations

import os
from typing import Literal

import torch
from torch import nn

from ppo_nerf import native

Kernel = Literal["auto", "onednn", "cpp"]
"""``fused_mlp``'s kernels: oneDNN's linear per layer in one autograd node, the tiled C++ kernel
(fp32 on the CPU only), or "auto": cpp where it can run, else onednn."""

EXTENSION = native.Extension("mlp", os.path.join(os.path.dirname(__file__), "csrc", "mlp.cpp"), ("-march=native",))
"""The tiled C++ kernel, built by the first fp32 CPU call that wants it (-march=native: the build
is this CPU's own, AVX2 + FMA here, and named after its flags too)."""


def _onednn(x: torch.Tensor) -> bool:
    """oneDNN's fused linear for x: on the CPU, and for bf16 only where oneDNN has bf16 kernels
    (AVX512-BF16 or AMX; elsewhere it cannot build the primitive, and addmm emulates bf16)."""
    if x.device.type != "cpu" or not torch.backends.mkldnn.is_available():
        return False
    return x.dtype != torch.bfloat16 or bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())


def _linear(x: torch.Tensor, w: torch.Tensor, b: torch.Tensor, relu: bool) -> torch.Tensor:
    if _onednn(x):
        return torch.ops.mkldnn._linear_pointwise(x, w, b, "relu" if relu else "none", [], "")
    y = torch.addmm(b, x, w.t())
    return y.relu_() if relu else y


class FusedMLPFunction(torch.autograd.Function):
    """y = MLP(x): Linear, ReLU, ..., Linear with weights ``params = (W0, b0, W1, b1, ...)``,
    computed in ``dtype``; y is returned in ``dtype``."""

    @staticmethod
    def forward(ctx, x, dtype, *params):  # type: ignore[override]
        ws = [p.to(dtype) for p in params[0::2]]
        bs = [p.to(dtype) for p in params[1::2]]
        h = x.to(dtype).contiguous()
        acts = [h]  # the input of every layer
        for i, (w, b) in enumerate(zip(ws, bs)):
            h = _linear(h, w, b, relu=i < len(ws) - 1)
            if i < len(ws) - 1:
                acts.append(h)
        ctx.x_dtype = x.dtype
        ctx.param_dtypes = [p.dtype for p in params]
        ctx.save_for_backward(*acts, *ws)
        return h

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        saved = ctx.saved_tensors
        n = len(saved) // 2
        acts, ws = saved[:n], saved[n:]
        g = grad.to(ws[0].dtype).contiguous()
        grads: list = [None] * (2 * n)
        grad_x = None
        for i in reversed(range(n)):
            grads[2 * i] = g.t().mm(acts[i]).to(ctx.param_dtypes[2 * i])
            grads[2 * i + 1] = g.sum(0, dtype=torch.float32).to(ctx.param_dtypes[2 * i + 1])
            if i > 0:
                # acts[i] is the previous layer's ReLU output: > 0 exactly where its input was
                g = torch.ops.aten.threshold_backward(g.mm(ws[i]), acts[i], 0)
            elif ctx.needs_input_grad[0]:
                grad_x = g.mm(ws[0]).to(ctx.x_dtype)
        return (grad_x, None, *grads)


class CppMLPFunction(torch.autograd.Function):
    """y = MLP(x) in fp32 by the tiled C++ kernel; weights ``params = (W0, b0, W1, b1, ...)``."""

    @staticmethod
    def forward(ctx, x, *params):  # type: ignore[override]
        ws, bs = list(params[0::2]), list(params[1::2])
        y, *acts = EXTENSION.module.mlp_forward(x, ws, bs, True)  # the kernel makes x contiguous where it is not
        ctx.save_for_backward(x, *acts, *params)
        ctx.n_acts = len(acts)
        return y

    @staticmethod
    def backward(ctx, grad):  # type: ignore[override]
        x, *rest = ctx.saved_tensors
        acts, params = rest[: ctx.n_acts], rest[ctx.n_acts:]
        need_x = ctx.needs_input_grad[0]
        grad = grad if grad.dtype == torch.float32 else grad.float()
        grad_x, *grads = EXTENSION.module.mlp_backward(grad, x, acts, list(params[0::2]), list(params[1::2]), need_x)
        return (grad_x if need_x else None, *grads)


def cpp_runs(linears: list[nn.Linear], device: torch.device, dtype: torch.dtype) -> bool:
    """Whether the C++ kernel can compute this MLP on ``device`` in ``dtype``: fp32 contiguous weights on
    the CPU, hidden widths that are multiples of 8, and an extension that builds (the first such call
    builds it)."""
    if dtype != torch.float32 or device.type != "cpu":
        return False
    if any(lin.weight.dtype != torch.float32 or lin.weight.device.type != "cpu" or not lin.weight.is_contiguous()
           for lin in linears):
        return False
    if any(lin.out_features % 8 for lin in linears[:-1]):
        return False
    return EXTENSION.load() is not None


def linear_layers(net: nn.Sequential) -> list[nn.Linear]:
    """The Linear layers of an ``mlp.mlp`` network (Linear, ReLU, ..., Linear), checked."""
    layers = list(net)
    linears = layers[0::2]
    if not all(isinstance(m, nn.Linear) for m in linears) or not all(isinstance(m, nn.ReLU) for m in layers[1::2]):
        raise ValueError("fused_mlp needs Linear, ReLU, ..., Linear")
    return linears  # type: ignore[return-value]


def fused_mlp(net: nn.Sequential, x: torch.Tensor, dtype: torch.dtype = torch.float32,
              kernel: Kernel = "auto") -> torch.Tensor:
    """``net(x)`` through one autograd node, computed and returned in ``dtype``: the C++ kernel where
    ``kernel`` allows it and it can run (``cpp_runs``), else the oneDNN node. "cpp" where it cannot
    run takes the oneDNN node too: the same maths."""
    linears = linear_layers(net)
    params = [t for lin in linears for t in (lin.weight, lin.bias)]
    if kernel != "onednn" and x.dtype == torch.float32 and x.dim() == 2 and cpp_runs(linears, x.device, dtype):
        if not torch.is_grad_enabled():  # rendering: no activations to save for a backward
            return EXTENSION.module.mlp_forward(x, params[0::2], params[1::2], False)[0]
        return CppMLPFunction.apply(x, *params)
    return FusedMLPFunction.apply(x, dtype, *params)


def reference_mlp(net: nn.Sequential, x: torch.Tensor, dtype: torch.dtype = torch.float32) -> torch.Tensor:
    """``net(x)`` by plain autograd, under the device's autocast for bf16 (the reference, and the
    CUDA path)."""
    with torch.autocast(device_type=x.device.type, dtype=torch.bfloat16, enabled=dtype == torch.bfloat16):
        return net(x)
