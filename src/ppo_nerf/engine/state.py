"""The training state a checkpoint carries beside the model, so that a stopped run continues
exactly where it was: optimisers, counters, the batch-size controller and every random-number
generator. Tensors and plain types only (checkpoints load with ``weights_only=True``)."""

from __future__ import annotations

import random
from dataclasses import asdict, dataclass

import numpy as np
import torch

from ppo_nerf.models import Model


@dataclass
class Progress:
    """The loop's counters: what the next step continues from."""

    step: int = 0
    """Steps taken (the next one is step + 1)."""
    elapsed: float = 0.0
    """Seconds of training so far, over every session of the run (what ``max_time`` counts)."""
    n_rays: int = 0
    """The batch-size controller's ray count for the next step."""
    rays_seen: int = 0
    """Rays trained on so far."""
    skipped_steps: int = 0
    """Steps whose update was skipped for a non-finite loss or gradient, in all."""
    checkpoint_seconds: float = 0.0
    """Seconds of ``elapsed`` spent writing checkpoints (the final one of each session aside)."""


def rng_state() -> dict:
    """Every generator training draws from: torch (CPU and each CUDA device), Python, NumPy."""
    keys, pos, has_gauss, gauss = np.random.get_state()[1:]
    state = {"torch": torch.get_rng_state(), "python": random.getstate(),
             "numpy": {"keys": torch.from_numpy(keys.astype(np.int64)), "pos": int(pos),
                       "has_gauss": int(has_gauss), "gauss": float(gauss)}}
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        state["cuda"] = torch.cuda.get_rng_state_all()
    return state


def set_rng_state(state: dict) -> None:
    torch.set_rng_state(state["torch"])
    version, internal, gauss = state["python"]
    random.setstate((version, tuple(internal), gauss))
    n = state["numpy"]
    np.random.set_state(("MT19937", n["keys"].numpy().astype(np.uint32), n["pos"], n["has_gauss"], n["gauss"]))
    if "cuda" in state and torch.cuda.is_available():
        if len(state["cuda"]) == torch.cuda.device_count():
            torch.cuda.set_rng_state_all(state["cuda"])


def capture(progress: Progress, optimizer: torch.optim.Optimizer, model: Model) -> dict:
    """The checkpoint's ``train_state``."""
    return {"progress": asdict(progress), "optimizer": optimizer.state_dict(),
            "agent": model.agent.training_state() if model.agent is not None else {}, "rng": rng_state()}


def restore(state: dict, optimizer: torch.optim.Optimizer, model: Model) -> Progress:
    """Puts a ``train_state`` back (the model's own weights are restored from the checkpoint's
    state dict first); the generators last, as the caller is about to take the next step."""
    optimizer.load_state_dict(state["optimizer"])
    if model.agent is not None:
        # "sampler": where checkpoints before the agent had its own home kept its Adam
        model.agent.load_training_state(state.get("agent") or state["sampler"])
    set_rng_state(state["rng"])
    return Progress(**state["progress"])
