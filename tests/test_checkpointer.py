"""When a checkpoint is due (by step, by time, neither), what its writes cost, and what --resume
finds in a run folder a SIGKILL left behind: an unfinished write, a sidecar with no checkpoint,
no checkpoint at all."""

import time

import pytest
import torch

from ppo_nerf.checkpoints import (latest_good_checkpoint, list_checkpoints, save_checkpoint, sidecar_path,
                                  unfinished_writes)
from ppo_nerf.configs import TrainConfig
from ppo_nerf.engine.checkpointer import Checkpointer, resume_point
from ppo_nerf.engine.state import Progress
from ppo_nerf.engine.run_log import NullLog


class _Lines(NullLog):
    def __init__(self):
        self.lines = []

    def line(self, record):
        self.lines.append(record)


def _saver(every=2000, seconds=60.0, elapsed=0.0):
    return Checkpointer(TrainConfig(checkpoint_every=every, checkpoint_seconds=seconds), Progress(elapsed=elapsed),
                        _Lines())


def test_due_by_step_and_by_training_time():
    s = _saver(every=10, seconds=60.0, elapsed=100.0)  # a resumed run: its checkpoint is at 100 s
    assert s.due(10, 101.0) and s.due(20, 101.0)
    assert not s.due(11, 159.9)
    assert s.due(11, 160.0)


def test_zero_turns_either_off():
    assert not _saver(every=0, seconds=0).due(2000, 1e6)
    assert not _saver(every=0, seconds=60).due(2000, 59.0) and _saver(every=0, seconds=60).due(7, 60.0)
    assert not _saver(every=2000, seconds=0).due(1999, 1e6) and _saver(every=2000, seconds=0).due(4000, 1.0)


def test_a_write_starts_as_early_as_the_last_one_took(tmp_path):
    s = _saver(every=0, seconds=60.0)
    s.progress.elapsed, s.progress.step = 60.0, 500

    def slow_save():
        time.sleep(0.05)
        return tmp_path / "step-000000500.ckpt"

    s.timed(slow_save)()
    w = s.last_write
    assert w >= 0.05 and s.last_elapsed == 60.0
    # the next write ends at the interval, not the interval plus its own length
    assert not s.due(501, 120.0 - w - 0.01) and s.due(501, 120.0 - w + 1e-6)
    assert s.progress.checkpoint_seconds == pytest.approx(w)
    line = s.log.lines[-1]
    assert line["checkpoint"] == "step-000000500.ckpt" and line["step"] == 500 and line["write_seconds"] >= 0.05
    assert line["checkpoint_share"] == pytest.approx(w / 60.0, rel=1e-3)


def test_a_failed_write_is_retried_an_interval_later_and_the_final_one_counts_apart(tmp_path):
    s = _saver(every=0, seconds=60.0)
    s.progress.elapsed = 61.0

    def full_disk():
        raise OSError(28, "No space left on device")

    with pytest.raises(OSError):
        s.timed(full_disk)()
    assert not s.due(2, 62.0) and s.due(2, 121.0)
    s.timed(lambda: tmp_path / "step-000000002.ckpt", final=True)()
    summary = s.summary()
    assert summary["checkpoints_written"] == 1 and summary["final_checkpoint_seconds"] >= 0
    assert summary["checkpoint_seconds"] == pytest.approx(s.progress.checkpoint_seconds, abs=1e-4)


def _state():
    return {"model": {"w": torch.ones(3)}, "train_state": {"progress": {"step": 1}}}


def test_resume_of_a_run_with_no_checkpoint_starts_over_in_one_line(tmp_path):
    lines = []
    assert resume_point(tmp_path, lines.append) is None
    assert len(lines) == 1 and "no checkpoint yet" in lines[0] and "step 0" in lines[0]
    (tmp_path / "checkpoints").mkdir()
    (tmp_path / "checkpoints" / ".step-000000007.ckpt.tmp").write_bytes(b"half a checkpoint")
    lines.clear()
    assert resume_point(tmp_path, lines.append) is None
    assert len(lines) == 1 and ".step-000000007.ckpt.tmp" in lines[0] and "not used" in lines[0]


def test_an_unfinished_write_is_named_never_read_and_cleaned_up(tmp_path):
    save_checkpoint(tmp_path, _state(), 5)
    d = tmp_path / "checkpoints"
    # What a SIGKILL between the sidecar and the rename of step 9 leaves.
    (d / ".step-000000009.ckpt.tmp").write_bytes(b"torn")
    sidecar_path(d / "step-000000009.ckpt").write_text('{"sha256": "0", "bytes": 4}')
    warned = []
    path, state = latest_good_checkpoint(tmp_path, warn=warned.append)
    assert path.name == "step-000000005.ckpt" and state["step"] == 5
    assert len(warned) == 1 and ".step-000000009.ckpt.tmp" in warned[0]
    save_checkpoint(tmp_path, _state(), 6)
    assert unfinished_writes(tmp_path) == []
    assert sorted(p.name for p in d.iterdir()) == ["step-000000005.ckpt", "step-000000005.ckpt.json",
                                                   "step-000000006.ckpt", "step-000000006.ckpt.json"]
    assert [p.name for p in list_checkpoints(tmp_path)] == ["step-000000005.ckpt", "step-000000006.ckpt"]


def test_the_sidecar_is_in_place_before_the_checkpoint(tmp_path, monkeypatch):
    import ppo_nerf.checkpoints as checkpoints

    seen = {}
    real = checkpoints.write_json

    def spy(path, data, **kw):
        seen["checkpoint_in_place"] = (tmp_path / "checkpoints" / "step-000000003.ckpt").exists()
        seen["temporary"] = bool(unfinished_writes(tmp_path))
        return real(path, data, **kw)

    monkeypatch.setattr(checkpoints, "write_json", spy)
    save_checkpoint(tmp_path, _state(), 3)
    assert seen == {"checkpoint_in_place": False, "temporary": True}
