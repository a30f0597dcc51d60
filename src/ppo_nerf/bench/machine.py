"""Where a benchmark ran: the machine, the device and the project's git commit."""

from __future__ import annotations

import os
import platform
import subprocess
from pathlib import Path
from typing import Optional

from ppo_nerf.allocator import huge_pages_state

PROJECT_ROOT = Path(__file__).resolve().parents[3]
"""The checkout this package is installed from (src/ppo_nerf/bench/ -> the repository)."""


def git_commit(root: Optional[Path] = None) -> Optional[dict]:
    """The project's git commit (and whether tracked files differ from it), or None outside a checkout."""
    root = Path(root) if root else PROJECT_ROOT
    try:
        sha = subprocess.run(["git", "-C", str(root), "rev-parse", "HEAD"], capture_output=True, text=True, timeout=10)
        if sha.returncode != 0:
            return None
        dirty = subprocess.run(["git", "-C", str(root), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=10)
        return {"commit": sha.stdout.strip(), "dirty": bool(dirty.stdout.strip()) if dirty.returncode == 0 else None}
    except (OSError, subprocess.SubprocessError):
        return None


def machine_info() -> dict:
    import torch

    info = {"platform": platform.platform(), "processor": platform.processor() or platform.machine(),
            "python": platform.python_version(), "cpu_count": os.cpu_count(), "torch_threads": torch.get_num_threads()}
    try:
        with open("/proc/cpuinfo") as f:
            model = next((l.split(":", 1)[1].strip() for l in f if l.startswith("model name")), None)
        if model:
            info["cpu_model"] = model
    except OSError:
        pass
    info["huge_pages"] = huge_pages_state()
    return info


def device_info(device) -> dict:
    import torch

    info = {"requested": None, "resolved": str(device), "cuda_available": torch.cuda.is_available()}
    if device.type == "cuda":
        info["cuda_device"] = torch.cuda.get_device_name(device)
        info["cuda_version"] = torch.version.cuda
    return info
