"""Data-parallel training under ``torchrun``: the process group, the device of each rank, the
DistributedDataParallel wrapper of the field, and the per-step agreement on when to stop.

``torchrun --nproc_per_node N -m ppo_nerf train ...`` starts N copies of the trainer with RANK,
WORLD_SIZE and LOCAL_RANK in their environment; ``session`` reads them, joins the group (gloo on
CPU, NCCL on CUDA) and leaves it at the end. Without them (plain ``ppo-nerf train``) it is a
single process and every collective is a no-op (ppo_nerf.collectives).

What each rank does (docs/distributed.md):
- draws its own rays (its generator is seeded with the rank);
- backpropagates through its own batch; DDP all-reduces (averages) the field's gradients, so
  every rank takes the same Adam step and the field stays one model;
- refreshes its share of the occupancy-grid cells, merged by a max over the ranks;
- scores its own PPO rollout rays; the rollouts are gathered and every rank takes the same
  policy update on the global batch;
- follows rank 0's clock and stop requests, broadcast every step, so all stop at the same step.
Rank 0 alone writes the run folder: logs, TensorBoard, checkpoints, the progress bar.
"""

from __future__ import annotations

import os
from contextlib import contextmanager
from dataclasses import dataclass
from datetime import timedelta
from typing import Iterator, Optional

import torch
import torch.distributed as dist
from torch import nn

from ppo_nerf import collectives
from ppo_nerf.errors import PPONeRFError
from ppo_nerf.losses import chroma_loss, line_of_sight_loss, packed_distortion_loss
from ppo_nerf.models import Model
from ppo_nerf.pipeline import resolve_device
from ppo_nerf.samplers.bins import unit_from_distances


@dataclass
class World:
    """This process's place among the ranks of a run."""

    rank: int = 0
    """0 .. world_size - 1; rank 0 writes the run folder."""
    world_size: int = 1
    """Processes training the one model (torchrun's WORLD_SIZE; 1 without torchrun)."""
    local_rank: int = 0
    """The rank on this machine: which GPU it takes."""

    @property
    def is_main(self) -> bool:
        return self.rank == 0

    @property
    def distributed(self) -> bool:
        return self.world_size > 1


def from_environment() -> World:
    """The ranks torchrun describes in the environment, else a single process."""
    try:
        return World(rank=int(os.environ.get("RANK", 0)), world_size=int(os.environ.get("WORLD_SIZE", 1)),
                     local_rank=int(os.environ.get("LOCAL_RANK", 0)))
    except ValueError as e:
        raise PPONeRFError(f"RANK / WORLD_SIZE / LOCAL_RANK must be integers (torchrun sets them): {e}") from None


def rank_device(world: World, name: str) -> torch.device:
    """``--device`` for this rank: under torchrun a CUDA device means the rank's own GPU."""
    device = resolve_device(name)
    if device.type == "cuda" and world.distributed:
        if world.local_rank >= torch.cuda.device_count():
            raise PPONeRFError(f"rank {world.rank}: LOCAL_RANK {world.local_rank} but only "
                               f"{torch.cuda.device_count()} GPU(s) here (--nproc_per_node at most that)")
        device = torch.device("cuda", world.local_rank)
        torch.cuda.set_device(device)
    return device


def backend_for(device: torch.device) -> str:
    """NCCL between GPUs, gloo between CPU processes."""
    return "nccl" if device.type == "cuda" else "gloo"


@contextmanager
def session(device_name: str, timeout_minutes: float = 30.0) -> Iterator[tuple[World, torch.device]]:
    """Joins torchrun's process group (where the environment names one) for the length of a run and
    leaves it after; yields this rank's world and device. A group someone else set up is kept."""
    world = from_environment()
    device = rank_device(world, device_name)
    own = world.distributed and not dist.is_initialized()
    if own:
        dist.init_process_group(backend_for(device), timeout=timedelta(minutes=timeout_minutes),
                                **({"device_id": device} if device.type == "cuda" else {}))
    try:
        yield world, device
    finally:
        if own and dist.is_initialized():
            dist.destroy_process_group()


class FieldStep(nn.Module):
    """One training forward (render, loss) whose parameters are exactly the optimiser's: what
    DistributedDataParallel wraps under torchrun, so DDP all-reduces the field's gradients and
    nothing else (the PPO agent's networks learn in their own update), and the step of a single
    process as it is."""

    def __init__(self, model: Model, params: list[nn.Parameter], distortion: float = 0.0, chroma: float = 0.0):
        super().__init__()
        self.params = nn.ParameterList(params)
        object.__setattr__(self, "model", model)  # not a submodule: DDP must not see the sampler's weights
        self.distortion = distortion  # TrainConfig.distortion_loss
        self.chroma = chroma  # TrainConfig.chroma_loss

    def forward(self, rays, background, target, progress: float, depth=None):
        """``depth``: (depth_first, depths (K,), weight, margin) where the batch's last K rays have a
        known depth (their depth loss joins the loss), else None."""
        out = self.model.training_forward(rays, background, progress)
        loss = self.model.training_loss(out, target)
        if self.chroma > 0:
            loss = loss + self.chroma * chroma_loss(out["rgb"], target)
        if self.distortion > 0 and len(out["weights"]) > 0:
            samples = out["ray_samples"]
            r = samples.ray_indices
            s = unit_from_distances(rays[r], torch.stack([samples.t_starts, samples.t_ends], 1))  # (S, 2)
            loss = loss + self.distortion * packed_distortion_loss(r, s[:, 0], s[:, 1], out["weights"], len(rays))
        if depth is not None and len(out["weights"]) > 0:
            first, depths, weight, margin = depth
            loss = loss + weight * line_of_sight_loss(out["ray_samples"], out["weights"], depths, first, margin)
        if not loss.requires_grad:
            # No sample reached the field on this rank (every ray culled): a zero gradient still has to
            # join the all-reduce that the other ranks wait in.
            loss = loss + 0.0 * sum(p.reshape(-1)[0] for p in self.params)
        return loss, out


def field_step(model: Model, optimizer: torch.optim.Optimizer, device: torch.device, ddp: bool,
               distortion: float = 0.0, chroma: float = 0.0) -> nn.Module:
    """The training step's forward over the optimiser's parameters: a ``FieldStep``, wrapped in DDP
    under torchrun (rank 0's values broadcast first; the whole model, the PPO networks and the grids
    too, is made rank 0's as well)."""
    params = [p for g in optimizer.param_groups for p in g["params"]]
    if not ddp:
        return FieldStep(model, params, distortion, chroma)
    from torch.nn.parallel import DistributedDataParallel

    collectives.broadcast_module_(model)
    # FieldStep holds parameters only, no buffers: nothing for DDP to sync in each forward.
    return DistributedDataParallel(FieldStep(model, params, distortion, chroma), device_ids=[device] if device.type == "cuda" else None)


def rank0_clock(elapsed: float, signum: Optional[int]) -> tuple[float, Optional[int]]:
    """Rank 0's elapsed seconds, and the signal any rank received (the highest number, SIGTERM over
    SIGINT): the same on every rank, so the learning-rate schedule, the time budget and a signal end
    every rank at one step."""
    if not collectives.active():
        return elapsed, signum
    t = torch.tensor([elapsed if collectives.is_main() else 0.0, float(signum or 0)], dtype=torch.float64,
                     device=collectives.small_tensor_device())
    collectives.all_reduce_(t, "max")
    return float(t[0]), (int(t[1]) or None)


def seed_rank(world: World, seed: int, step: int) -> None:
    """Rank r > 0 draws its own rays, backgrounds and jitter: its generator is seeded from (seed, rank,
    step). Rank 0 keeps the run's generator, so a 1-rank run and rank 0 of an N-rank run draw alike."""
    if world.rank > 0:
        torch.manual_seed(((seed * 1_000_003 + world.rank) * 1_000_033 + step) % (1 << 63))


def global_step_stats(loss: float, finite: bool, n_samples: int, n_rays: int) -> tuple[float, bool, int, int]:
    """The step's mean loss over the ranks, whether every rank's was finite, and the samples and rays
    of all the ranks together (what the log and the batch-size controller use)."""
    if not collectives.active():
        return loss, finite, n_samples, n_rays
    t = torch.tensor([loss if finite else 0.0, float(not finite), float(n_samples), float(n_rays)],
                     dtype=torch.float64, device=collectives.small_tensor_device())
    collectives.all_reduce_(t, "sum")
    n = collectives.world_size()
    return float(t[0]) / n, bool(t[1] == 0), int(t[2]), int(t[3])
