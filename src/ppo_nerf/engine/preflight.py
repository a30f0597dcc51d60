"""Checks before a run starts, so that a mistake costs seconds, not the run: the output folder is
writable and its disk has room for the checkpoints the run will keep."""

from __future__ import annotations

import shutil
from pathlib import Path

import torch

from ppo_nerf.errors import PPONeRFError
from ppo_nerf.files import atomic_write_bytes

MARGIN_BYTES = 64 * 2 ** 20
"""Room for logs, TensorBoard events and eval outputs besides the checkpoints."""


def checkpoint_bytes(model: torch.nn.Module, optimizer: torch.optim.Optimizer) -> int:
    """About how large one resumable checkpoint of this model is: its state dict plus the optimiser's
    moments (Adam keeps two per parameter), plus a learning sampler's own optimiser."""
    model_bytes = sum(t.numel() * t.element_size() for t in model.state_dict().values())
    params = [p for g in optimizer.param_groups for p in g["params"]]
    moments = 2 * sum(p.numel() * p.element_size() for p in params)
    sampler_opt = getattr(getattr(model, "sampler", None), "optimizer", None)
    if sampler_opt is not None:
        moments += 2 * sum(p.numel() * p.element_size() for g in sampler_opt.param_groups for p in g["params"])
    return model_bytes + moments


def clear_run(run_dir: Path) -> None:
    """What an earlier run left in ``run_dir`` (`train --overwrite`): its checkpoints, log, summary and
    TensorBoard events, so that eval cannot take an old run's later step for the new run's. Called
    after the folder was found writable; config.json and scene.json are written anew by the run."""
    run_dir = Path(run_dir)
    shutil.rmtree(run_dir / "checkpoints", ignore_errors=True)
    for old in ["train_log.jsonl", "train_summary.json", *(p.name for p in run_dir.glob("events.out.tfevents.*"))]:
        (run_dir / old).unlink(missing_ok=True)


def check_output_folder(run_dir: Path, bytes_per_checkpoint: int, checkpoints: int) -> None:
    """PPONeRFError (one line) where ``run_dir`` cannot be written or its disk lacks room for
    ``checkpoints`` checkpoints (one more than are kept: the newest is written before the oldest goes)."""
    run_dir = Path(run_dir)
    try:
        run_dir.mkdir(parents=True, exist_ok=True)
        probe = run_dir / ".write-test"
        atomic_write_bytes(probe, b"ok", durable=False)
        probe.unlink()
    except OSError as e:
        raise PPONeRFError(f"{run_dir}: cannot write the run folder ({e.strerror or type(e).__name__})") from None
    free = shutil.disk_usage(run_dir).free
    need = checkpoints * bytes_per_checkpoint + MARGIN_BYTES
    if free < need:
        mib = lambda n: f"{n / 2 ** 20:,.0f} MiB"  # noqa: E731
        raise PPONeRFError(f"{run_dir}: {mib(free)} free on its disk, but {checkpoints} checkpoints of about "
                           f"{mib(bytes_per_checkpoint)} and logs need {mib(need)} (free some space, pick another "
                           f"--output, or keep fewer checkpoints)")
