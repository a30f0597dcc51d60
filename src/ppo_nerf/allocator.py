"""Transparent huge pages for torch's large CPU tensors: asked for before torch is imported.

A training step allocates its large tensors afresh: the hash table's gradient (67 MB at T=2^19),
the batch's (N, 64) activations and their gradients. glibc gives allocations over 32 MB back to
the kernel when they are freed, and the next step takes a page fault for every 4 KB page it
touches again: on lego (ngp-occ, 2 cores) 3.8 million faults in 47 s, 15 % of the CPU time spent
in the kernel. With ``THP_MEM_ALLOC_ENABLE=1`` torch's CPU allocator aligns every allocation of
2 MB or more to 2 MB and asks the kernel (``madvise``) to back it with huge pages: one fault per
2 MB. docs/benchmarks.md ("Huge pages") has what it buys.

torch reads the variable once, at its first CPU allocation (which may come as early as its own
import), so the request must come before torch is imported: ``ppo_nerf.cli`` imports this module
first, and child processes (bench's runs, torchrun's workers) inherit the variable. A user's own ``THP_MEM_ALLOC_ENABLE`` wins (0 turns it off). The
kernel honours the request where ``/sys/kernel/mm/transparent_hugepage/enabled`` is ``madvise`` or
``always``; elsewhere (``never``, not Linux) nothing changes. CUDA tensors are not affected.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Optional

VARIABLE = "THP_MEM_ALLOC_ENABLE"
"""The environment variable torch's CPU allocator reads (c10's alloc_cpu)."""

SYSFS_MODE = Path("/sys/kernel/mm/transparent_hugepage/enabled")
"""Where Linux says whether it honours huge-page requests: 'always [madvise] never'."""


def request_huge_pages() -> None:
    """Ask torch for huge pages, unless the user's environment says otherwise. Call before
    ``import torch``; afterwards it only sets the variable for child processes."""
    os.environ.setdefault(VARIABLE, "1")


def kernel_mode(path: Path = SYSFS_MODE) -> Optional[str]:
    """The kernel's transparent-huge-page mode (the bracketed word), or None where it cannot be read."""
    try:
        text = path.read_text()
    except OSError:
        return None
    start, end = text.find("["), text.find("]")
    return text[start + 1:end] if 0 <= start < end else None


def huge_pages_state(path: Path = SYSFS_MODE) -> dict:
    """The variable, the kernel's mode, and whether torch's large tensors get huge pages (the
    variable is 1 and the kernel honours ``madvise``; true for the CLI, which asks before torch is
    imported). Recorded in each run's summary."""
    value = os.environ.get(VARIABLE)
    mode = kernel_mode(path)
    return {VARIABLE: value, "kernel_mode": mode, "in_use": value == "1" and mode in ("madvise", "always")}

