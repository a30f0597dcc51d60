"""The few collectives data-parallel training needs, each a no-op in a single process.

Every layer that must agree across ranks (the occupancy grid's refresh, the PPO agent's update,
the trainer's stop decision) calls these instead of ``torch.distributed`` directly, so the same
code runs unchanged under ``python -m ppo_nerf train`` and under ``torchrun``. Setting up the
process group is the trainer's business (engine/distributed.py).
"""

from __future__ import annotations

from typing import Iterable, Sequence

import torch
import torch.distributed as dist


def active() -> bool:
    """Whether this process is one of several ranks of an initialised process group."""
    return dist.is_available() and dist.is_initialized() and dist.get_world_size() > 1


def world_size() -> int:
    return dist.get_world_size() if active() else 1


def rank() -> int:
    return dist.get_rank() if active() else 0


def is_main() -> bool:
    """Rank 0, or the only process: the one that writes logs, checkpoints and the progress bar."""
    return rank() == 0


def small_tensor_device() -> torch.device:
    """Where a few scalars to reduce must live: NCCL reduces GPU memory only, gloo CPU memory."""
    if active() and dist.get_backend() == "nccl":
        return torch.device("cuda", torch.cuda.current_device())
    return torch.device("cpu")


def all_reduce_(t: torch.Tensor, op: str = "sum") -> torch.Tensor:
    """In place over every rank: "sum" or "max"."""
    if active():
        dist.all_reduce(t, op={"sum": dist.ReduceOp.SUM, "max": dist.ReduceOp.MAX}[op])
    return t


def broadcast_(tensors: Iterable[torch.Tensor], src: int = 0) -> None:
    """Every rank's tensors become rank ``src``'s (in place)."""
    if active():
        for t in tensors:
            dist.broadcast(t.data if isinstance(t, torch.nn.Parameter) else t, src)


def broadcast_module_(module: torch.nn.Module, src: int = 0) -> None:
    """Every parameter and buffer of ``module`` becomes rank ``src``'s: one model on every rank."""
    broadcast_(list(module.parameters()) + list(module.buffers()), src)


def gather_rows(t: torch.Tensor) -> torch.Tensor:
    """(n_r, ...) on each rank -> (sum n_r, ...) on every rank, in rank order (the counts may differ)."""
    if not active():
        return t
    n = torch.tensor([t.shape[0]], device=t.device)
    counts = [torch.zeros_like(n) for _ in range(world_size())]
    dist.all_gather(counts, n)
    counts_ = [int(c) for c in counts]
    top = max(counts_)
    padded = t.new_zeros((top,) + t.shape[1:])
    padded[:t.shape[0]] = t
    parts = [torch.empty_like(padded) for _ in counts_]
    dist.all_gather(parts, padded.contiguous())
    return torch.cat([p[:c] for p, c in zip(parts, counts_)])


def gather_rows_many(tensors: Sequence[torch.Tensor]) -> list[torch.Tensor]:
    """``gather_rows`` of each tensor (bool tensors travel as uint8: gloo reduces no bool)."""
    out = []
    for t in tensors:
        if t.dtype == torch.bool:
            out.append(gather_rows(t.to(torch.uint8)).bool())
        else:
            out.append(gather_rows(t))
    return out


def my_share(x: torch.Tensor) -> torch.Tensor:
    """This rank's rows of ``x`` (every world_size-th one, from its rank): work split over the ranks."""
    return x[rank()::world_size()] if active() else x
