"""Which precision the field's MLPs run in: ``--precision auto|fp32|bf16``; and TF32 on CUDA.

bf16 pays only where the CPU multiplies bf16 in hardware (AMX-BF16 tiles or AVX512-BF16 dot
products): there oneDNN's bf16 matmuls are several times faster than fp32; elsewhere bf16 is
emulated and slower. So ``auto`` picks bf16 on such CPUs and fp32 on other CPUs. On CUDA
``auto`` picks bf16 where the GPU multiplies bf16 in hardware (compute capability 8.0 and up:
Ampere, Hopper), fp32 on older cards; bf16 there runs CUDA's autocast around the MLPs. No fp16:
its gradients underflow without loss scaling (an MLP weight's gradient is a mean over 2^18
samples), and bf16 has fp32's range. Master weights, the volume rendering, the loss and the
optimiser are fp32 in every case: only the MLPs' matmuls and activations are bf16.

``auto`` is resolved once, when a run starts (``resolve_precision``), and the resolved value is
what config.json keeps, so eval and ``--resume`` run what training ran, whatever machine they
are on. A field built from an unresolved ``auto`` (a config written before this setting
existed) runs fp32, as those runs did.

On CUDA, fp32 matmuls (the PPO agent's networks, the nerf preset's MLP, an fp32 field) may use
TF32 tensor cores (``allow_tf32``): 10 mantissa bits in the products, fp32 sums, as Instant-NGP
and most NeRF code run. The CPU's matmuls are left as they are (bit-identical runs).
"""

from __future__ import annotations

import logging
import typing
from pathlib import Path
from typing import Literal

import torch

from ppo_nerf.errors import PPONeRFError

logger = logging.getLogger(__name__)

Precision = Literal["auto", "fp32", "bf16"]
"""``NGPFieldConfig.precision``'s choices (and ``--precision``'s)."""
PRECISIONS = typing.get_args(Precision)
BF16_FLAGS = ("amx_bf16", "avx512_bf16")
"""/proc/cpuinfo flags of hardware bf16 matmul units (Intel AMX, AVX512-BF16; AMD Zen 4 has the latter)."""


def cpu_bf16_flags(cpuinfo: str = "/proc/cpuinfo") -> list[str]:
    """The bf16 flags this CPU reports (empty where it has none or the file cannot be read)."""
    try:
        text = Path(cpuinfo).read_text()
    except OSError:
        return []
    flags: set[str] = set()
    for line in text.splitlines():
        if line.startswith("flags"):
            flags.update(line.split(":", 1)[-1].split())
            break  # every core reports the same flags
    return [f for f in BF16_FLAGS if f in flags]


def cpu_has_bf16_units() -> bool:
    """Whether bf16 matmuls run in hardware here: the cpuinfo flags, and oneDNN agreeing."""
    if not cpu_bf16_flags():
        return False
    try:
        return bool(torch.ops.mkldnn._is_mkldnn_bf16_supported())
    except (AttributeError, RuntimeError):  # a torch without oneDNN: no fast bf16 matmul either
        return False


def check_precision(name: str) -> str:
    if name not in PRECISIONS:
        raise PPONeRFError(f"precision {name!r}: expected one of {', '.join(PRECISIONS)}")
    return name


def cuda_has_bf16_units(device: torch.device) -> bool:
    """Whether ``device`` (CUDA) multiplies bf16 in hardware: compute capability 8.0 or later."""
    try:
        return torch.cuda.get_device_capability(device) >= (8, 0)
    except (AssertionError, RuntimeError, ValueError):  # no CUDA here after all
        return False


def resolve_precision(requested: str, device: torch.device) -> str:
    """``auto`` -> "bf16" on a CPU or a GPU with bf16 units, else "fp32"; "fp32"/"bf16" stay as
    given (bf16 on a CPU without the units works, slowly, with a warning)."""
    check_precision(requested)
    if requested == "auto":
        units = cpu_has_bf16_units() if device.type == "cpu" else device.type == "cuda" and cuda_has_bf16_units(device)
        return "bf16" if units else "fp32"
    if requested == "bf16" and device.type == "cpu" and not cpu_has_bf16_units():
        logger.warning("precision bf16: this CPU has no bf16 units (%s); bf16 is emulated and slower than fp32",
                       "/".join(BF16_FLAGS))
    return requested


def compute_dtype(precision: str) -> torch.dtype:
    """The dtype the MLPs compute in; an unresolved "auto" (an older run's config) is fp32."""
    return torch.bfloat16 if check_precision(precision) == "bf16" else torch.float32


def describe(precision: str, device: torch.device) -> str:
    """One line for the training log: the choice and why."""
    if device.type != "cpu":
        return f"precision {precision} on {device.type}"
    flags = cpu_bf16_flags()
    return f"precision {precision} (CPU bf16 units: {', '.join(flags) if flags else 'none'})"


def allow_tf32(device: torch.device) -> None:
    """On CUDA, let fp32 matmuls use TF32 tensor cores (process-wide); on any other device nothing.

    torch's newer ``fp32_precision`` setting where this torch has it (the older ``allow_tf32``
    flag is deprecated there), else ``allow_tf32``; both touch CUDA's matmuls only, never the CPU's."""
    if device.type != "cuda":
        return
    matmul = torch.backends.cuda.matmul
    if hasattr(matmul, "fp32_precision"):
        matmul.fp32_precision = "tf32"
    else:
        matmul.allow_tf32 = True
