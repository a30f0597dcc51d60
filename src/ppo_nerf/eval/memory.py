"""Peak memory: CUDA max allocated on a GPU, peak resident set size of this process on the CPU."""

from __future__ import annotations

import resource
import sys

import torch


def reset_peak(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.reset_peak_memory_stats(device)


def rss_to_mb(ru_maxrss: int) -> float:
    """``ru_maxrss`` (of getrusage or wait4) in MiB: bytes on macOS, KiB on Linux."""
    return ru_maxrss / 2 ** 20 if sys.platform == "darwin" else ru_maxrss / 1024


def peak_memory_mb(device: torch.device) -> float:
    if device.type == "cuda":
        return torch.cuda.max_memory_allocated(device) / 2 ** 20
    return rss_to_mb(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss)


def synchronize(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)
