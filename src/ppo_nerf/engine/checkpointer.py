"""When the training loop writes a checkpoint, and what writing them costs.

A checkpoint is due every ``checkpoint_every`` steps and every ``checkpoint_seconds`` of training
(the clock of ``Progress.elapsed``, which counts every session of the run), whichever comes first.
By time, a write starts as early as the last one took, so that the newest checkpoint on disk is
never more than the interval plus one step behind the training: what a SIGKILL can lose.

The seconds spent writing are added to ``Progress.checkpoint_seconds`` (they count against the
run's time budget like any other work) and show in train_log.jsonl, one line per checkpoint, and
in train_summary.json.
"""

from __future__ import annotations

import time
from pathlib import Path
from typing import Callable, Optional

from ppo_nerf.checkpoints import latest_good_checkpoint, list_checkpoints, unfinished_writes
from ppo_nerf.configs import TrainConfig
from ppo_nerf.engine.state import Progress


def resume_point(run_dir: Path, say: Callable[[str], None]) -> Optional[tuple[Path, dict]]:
    """The checkpoint ``--resume`` continues from (path, contents), or None where the run has none
    yet (killed in its first minute): it then starts over from step 0 with its saved config. A run
    whose checkpoints all fail to verify is a CheckpointError, not a restart: they are its work."""
    if list_checkpoints(run_dir):
        return latest_good_checkpoint(run_dir, warn=say, require="train_state")
    partial = unfinished_writes(run_dir)
    note = f" (its unfinished write {partial[-1].name} is not used)" if partial else ""
    say(f"{run_dir}: no checkpoint yet{note}; starting over from step 0 with the run's saved config")
    return None


class Checkpointer:
    """Decides when a checkpoint is due and times every write; the trainer calls ``due`` after each
    step and wraps its save in ``timed``."""

    def __init__(self, tc: TrainConfig, progress: Progress, log) -> None:
        self.every_steps = tc.checkpoint_every
        self.every_seconds = tc.checkpoint_seconds
        self.progress = progress
        self.log = log
        self.last_elapsed = progress.elapsed
        """The training time the newest checkpoint holds (a resumed run's checkpoint to begin with)."""
        self.last_write = 0.0
        self.final_seconds = 0.0
        self.written = 0

    def due(self, step: int, elapsed: float) -> bool:
        """Whether to save after ``step``, at ``elapsed`` seconds of training."""
        if self.every_steps > 0 and step % self.every_steps == 0:
            return True
        return self.every_seconds > 0 and elapsed + self.last_write - self.last_elapsed >= self.every_seconds

    def timed(self, save: Callable[[], Path], final: bool = False) -> Callable[[], Path]:
        """``save`` (which writes the state at ``progress.elapsed``), timed and logged. A write that
        fails is tried again one interval later, not at the next step."""
        def run() -> Path:
            p, t = self.progress, time.perf_counter()
            state_elapsed = p.elapsed
            try:
                path = save()
            finally:
                seconds = time.perf_counter() - t
                self.last_elapsed, self.last_write = state_elapsed, seconds
                if final:
                    self.final_seconds += seconds
                else:
                    p.checkpoint_seconds += seconds
            self.written += 1
            self.log.line({"step": p.step, "time": state_elapsed, "checkpoint": path.name,
                           "write_seconds": round(seconds, 4), "final": final, **self.summary()})
            return path
        return run

    def summary(self) -> dict:
        """The cost so far: seconds writing inside the training time, their share of it, the final
        checkpoint's write (after the clock stopped) and how many this session wrote."""
        p = self.progress
        return {"checkpoint_seconds": round(p.checkpoint_seconds, 4),
                "checkpoint_share": p.checkpoint_seconds / max(p.elapsed, 1e-9),
                "final_checkpoint_seconds": round(self.final_seconds, 4), "checkpoints_written": self.written}
