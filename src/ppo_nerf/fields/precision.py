"""Which precision the field's MLPs run in: ``--precision auto|fp32|bf16``.

bf16 pays only where the CPU multiplies bf16 in hardware (AMX-BF16 tiles or AVX512-BF16 dot
products): there oneDNN's bf16 matmuls are several times faster than fp32; elsewhere bf16 is
emulated and slower. So ``auto`` picks bf16 on such CPUs and fp32 everywhere else. On CUDA
``auto`` keeps fp32 (the project's GPU path has not been measured in bf16); ``bf16`` there runs
CUDA's own autocast. Master weights, the volume rendering, the loss and the optimiser are fp32
in every case: only the MLPs' matmuls and activations are bf16.

``auto`` is resolved once, when a run starts (``resolve_precision``), and the resolved value is
what config.json keeps, so eval and ``--resume`` run what training ran, whatever machine they
are on. A field built from an unresolved ``auto`` (a config written before this setting
existed) runs fp32, as those runs did.
"""

from __future__ import annotations

import logging
from pathlib import Path

import torch

from ppo_nerf.errors import PPONeRFError

logger = logging.getLogger(__name__)

PRECISIONS = ("auto", "fp32", "bf16")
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


def resolve_precision(requested: str, device: torch.device) -> str:
    """``auto`` -> "bf16" on a CPU with bf16 units, else "fp32"; "fp32"/"bf16" stay as given
    (bf16 on a CPU without the units works, slowly, with a warning)."""
    check_precision(requested)
    if requested == "auto":
        return "bf16" if device.type == "cpu" and cpu_has_bf16_units() else "fp32"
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
