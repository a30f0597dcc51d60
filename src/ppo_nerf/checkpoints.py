"""Checkpoints in a run folder: written durably, verified on load, pruned to the last few.

    RUN/checkpoints/step-000001000.ckpt       torch.save of tensors and plain types only, so it
                                              loads with torch.load(weights_only=True): the model,
                                              and for resuming the training state
    RUN/checkpoints/step-000001000.ckpt.json  the sidecar: format version, step, bytes, SHA-256

A checkpoint is streamed to a hidden temporary (``.step-000001000.ckpt.tmp``) and hashed as it
goes; its sidecar is written next, and the temporary is renamed into place last. So a checkpoint
in place always has its sidecar, and a SIGKILL at any moment (the out-of-memory killer, a power
cut) leaves the checkpoints before as they were, plus at most a temporary and a sidecar with no
checkpoint: neither is ever read, and the next save removes both. A checkpoint whose bytes do not
match its sidecar is corrupt (truncated by a full disk, damaged by a copy). Checkpoints from before
sidecars existed (format 1) load unverified.
"""

from __future__ import annotations

import hashlib
import json
import os
import re
import time
from datetime import datetime, timezone
from pathlib import Path
from typing import Callable, Optional

import torch

from ppo_nerf.errors import CheckpointError, TrainingError
from ppo_nerf.files import atomic_write, write_json

FORMAT_VERSION = 2
"""2: sidecar with SHA-256, optional training state; 1: the model alone, no sidecar."""

PAUSE_ENV = "PPO_NERF_TEST_CHECKPOINT_PAUSE"
"""Tests only: seconds a save waits with its bytes and sidecar written but before the rename, so
that a test's SIGKILL lands in the middle of a checkpoint write for certain."""


def checkpoint_path(run_dir: Path, step: int) -> Path:
    return Path(run_dir) / "checkpoints" / f"step-{step:09d}.ckpt"


def sidecar_path(path: Path) -> Path:
    return Path(path).with_name(Path(path).name + ".json")


def list_checkpoints(run_dir: Path) -> list[Path]:
    """The run's checkpoints, oldest first."""
    d = Path(run_dir) / "checkpoints"
    if not d.is_dir():
        return []
    return sorted(p for p in d.glob("step-*.ckpt") if re.fullmatch(r"step-\d+\.ckpt", p.name))


def unfinished_writes(run_dir: Path) -> list[Path]:
    """Temporaries of checkpoint writes that never finished (a SIGKILL, a second signal)."""
    return sorted((Path(run_dir) / "checkpoints").glob(".step-*.tmp"))


class _HashingWriter:
    """A file wrapper that hashes and counts what torch.save writes through it: the sidecar then
    needs no second read of the file (half of a checkpoint's cost at 200 MB)."""

    def __init__(self, f):
        self.f, self.h, self.n = f, hashlib.sha256(), 0

    def write(self, data) -> int:
        self.h.update(data)
        self.n += memoryview(data).nbytes
        return self.f.write(data)

    def flush(self) -> None:
        self.f.flush()


def _sha256(path: Path) -> tuple[str, int]:
    h, n = hashlib.sha256(), 0
    with open(path, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
            n += len(block)
    return h.hexdigest(), n


def nonfinite_tensors(state: dict, prefix: str = "") -> list[str]:
    """Names of the floating-point tensors in a (nested) state dict that hold NaN or infinity."""
    bad = []
    for k, v in state.items():
        name = f"{prefix}{k}"
        if isinstance(v, dict):
            bad += nonfinite_tensors(v, name + ".")
        elif torch.is_tensor(v) and v.is_floating_point() and not bool(torch.isfinite(v).all()):
            bad.append(name)
    return bad


def save_checkpoint(run_dir: Path, state: dict, step: int, keep: int = 2, keep_every: int = 0) -> Path:
    """Writes ``state`` (``model``: a state dict; anything else: tensors and plain types) as the
    checkpoint of ``step``, then prunes: the last ``keep`` stay, and every multiple of ``keep_every``.

    Refuses (TrainingError) a model with non-finite values: such a checkpoint would replace a good one.
    An OSError of the write (a full disk) propagates, with the previous checkpoints untouched."""
    bad = nonfinite_tensors(state.get("model", {}))
    if bad:
        raise TrainingError(f"not saving step {step}: non-finite values in {', '.join(bad[:3])}"
                            + (f" and {len(bad) - 3} more" if len(bad) > 3 else ""))
    path = checkpoint_path(run_dir, step)
    path.parent.mkdir(parents=True, exist_ok=True)
    payload = {"format_version": FORMAT_VERSION, "step": int(step), **state}

    def write(f) -> None:
        out = _HashingWriter(f)
        torch.save(payload, out)
        # The sidecar before the rename: a checkpoint in place is never without one.
        write_json(sidecar_path(path), {"format_version": FORMAT_VERSION, "step": int(step), "bytes": out.n,
                                        "sha256": out.h.hexdigest(), "resumable": "train_state" in state,
                                        "written_at": datetime.now(timezone.utc).isoformat(timespec="seconds")})
        time.sleep(float(os.environ.get(PAUSE_ENV) or 0))

    atomic_write(path, write)
    prune(run_dir, keep, keep_every)
    return path


def prune(run_dir: Path, keep: int, keep_every: int = 0) -> None:
    """Deletes all but the newest ``keep`` checkpoints (and their sidecars), except pinned steps."""
    # Writes that never finished (a SIGKILL, a second signal): the temporary, and a sidecar whose
    # checkpoint never arrived.
    for stale in unfinished_writes(run_dir):
        stale.unlink(missing_ok=True)
    for side in (Path(run_dir) / "checkpoints").glob("step-*.ckpt.json"):
        if not side.with_suffix("").is_file():
            side.unlink(missing_ok=True)
    if keep <= 0:
        return
    for old in list_checkpoints(run_dir)[:-keep]:
        step = int(old.stem.split("-")[1])
        if keep_every > 0 and step % keep_every == 0:
            continue
        old.unlink(missing_ok=True)
        sidecar_path(old).unlink(missing_ok=True)


def read_checkpoint(path: Path) -> dict:
    """The checkpoint's contents, verified against its sidecar where it has one; a missing, truncated
    or foreign file is a CheckpointError that names it, in one line."""
    path = Path(path)
    if not path.is_file():
        raise CheckpointError(f"{path}: checkpoint not found")
    side = sidecar_path(path)
    if side.is_file():
        try:
            meta = json.loads(side.read_text())
            expected, expected_bytes = meta["sha256"], int(meta["bytes"])
        except (OSError, ValueError, KeyError, TypeError) as e:
            raise CheckpointError(f"{side}: unreadable checkpoint sidecar ({type(e).__name__})") from None
        digest, size = _sha256(path)
        if size != expected_bytes:
            raise CheckpointError(f"{path}: truncated or corrupt checkpoint ({size} bytes, its sidecar says "
                                  f"{expected_bytes})")
        if digest != expected:
            raise CheckpointError(f"{path}: corrupt checkpoint (SHA-256 differs from its sidecar)")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
        if not isinstance(state, dict) or "model" not in state or "step" not in state:
            raise ValueError("not a ppo-nerf checkpoint")
        return state
    except Exception as e:  # a truncated or foreign file: say which and why, in one line
        msg = str(e).strip().splitlines()[0] if str(e).strip() else type(e).__name__
        raise CheckpointError(f"{path}: corrupt or incompatible checkpoint ({msg[:200]})") from None


def latest_good_checkpoint(run_dir: Path, warn: Callable[[str], None] = print,
                           require: Optional[str] = None) -> tuple[Path, dict]:
    """The newest checkpoint that verifies (and holds the key ``require``), saying which newer ones
    were passed over and why; CheckpointError where none does."""
    ckpts = list_checkpoints(run_dir)
    if not ckpts:
        raise CheckpointError(f"{Path(run_dir) / 'checkpoints'}: no checkpoint found")
    for tmp in unfinished_writes(run_dir):
        warn(f"{tmp}: an unfinished checkpoint write (stopped while writing); not used")
    problems = []
    for path in reversed(ckpts):
        try:
            state = read_checkpoint(path)
        except CheckpointError as e:
            problems.append(str(e))
            warn(f"{e}; trying the previous checkpoint")
            continue
        if require is not None and require not in state:
            problems.append(f"{path}: has no {require} (written before checkpoints could be resumed)")
            warn(f"{problems[-1]}; trying the previous checkpoint")
            continue
        return path, state
    raise CheckpointError(f"{Path(run_dir) / 'checkpoints'}: no usable checkpoint ({problems[0]})")
