"""SIGKILL for real: a training run on a generated scene is killed at seeded random moments, once
before its first checkpoint and once in the middle of a checkpoint write (the test hook holds every
write open), and resumed each time. After each kill every checkpoint in place verifies, and the
newest is at most one checkpoint interval (plus a step) of training behind the last step logged; at
the end the run reaches its step budget and `eval` reads that step.

PPO_NERF_KILL_SOAK=N adds N more random kills (a longer soak; off in the suite)."""

import json
import os
import random
import signal
import subprocess
import sys
import time
from pathlib import Path

from ppo_nerf.checkpoints import PAUSE_ENV, list_checkpoints, read_checkpoint, sidecar_path, unfinished_writes
from ppo_nerf.cli import main
from ppo_nerf.pipeline import load_config, save_config

SEED = 24
STEPS = 300
INTERVAL = 1.0
"""--checkpoint-seconds of every session."""
PAUSE = 0.4
"""How long the test hook holds each checkpoint write between its temporary and the rename."""


def _launch(run: Path, err: Path, pause: float = PAUSE) -> subprocess.Popen:
    cmd = [sys.executable, "-m", "ppo_nerf", "train", "--resume", str(run), "--device", "cpu",
           "--checkpoint-seconds", str(INTERVAL)]
    return subprocess.Popen(cmd, stdout=subprocess.DEVNULL, stderr=open(err, "w"),
                            env={**os.environ, PAUSE_ENV: str(pause), "PYTHONUNBUFFERED": "1"})


def _log(run: Path) -> list[dict]:
    path = run / "train_log.jsonl"
    records = []
    for line in path.read_text().splitlines() if path.is_file() else []:
        try:
            records.append(json.loads(line))
        except ValueError:  # a line cut short by a kill: not expected (one write a line), not fatal here
            pass
    return records


def _wait(proc, what, until, timeout=120.0) -> None:
    deadline = time.monotonic() + timeout
    while not until():
        assert proc.poll() is None, f"training exited ({proc.returncode}) before {what}"
        assert time.monotonic() < deadline, f"timed out waiting for {what}"
        time.sleep(0.01)


def _newest(run: Path) -> tuple[int, float]:
    """(step, training seconds) of the newest checkpoint, after checking that every one in place verifies."""
    states = [read_checkpoint(p) for p in list_checkpoints(run)]
    assert all(sidecar_path(p).is_file() for p in list_checkpoints(run))
    if not states:
        return 0, 0.0
    return states[-1]["step"], states[-1]["train_state"]["progress"]["elapsed"]


def _kill_and_check(proc, run: Path, seen: int, start: float) -> tuple[int, float]:
    proc.kill()
    proc.wait(timeout=30)
    assert proc.returncode == -9
    step, elapsed = _newest(run)
    # The session's training clock: from the checkpoint it started from, then each step logged.
    times = [start] + [r["time"] for r in _log(run)[seen:] if "loss" in r]
    one_step = max(b - a for a, b in zip(times, times[1:]))
    behind = times[-1] - elapsed
    assert behind <= INTERVAL + one_step + 0.05, (behind, one_step, step)
    return step, elapsed


def _stop_inside_a_write(proc, run: Path, stale: set, rng: random.Random) -> Path:
    """Waits for a checkpoint write, lets it run a random part of its held pause, then stops the process
    (SIGSTOP) and returns the write's temporary if it is still unfinished: the kill that follows lands
    inside the write even where this test process wakes late on a loaded machine. A write that
    finished meanwhile is let go (SIGCONT), and the next one is tried."""
    for _ in range(10):
        _wait(proc, "a checkpoint write", lambda: set(unfinished_writes(run)) - stale)
        time.sleep(rng.uniform(0.0, PAUSE / 2))
        proc.send_signal(signal.SIGSTOP)
        cut = set(unfinished_writes(run)) - stale
        if cut:
            (path,) = cut
            return path
        proc.send_signal(signal.SIGCONT)
    raise AssertionError("no checkpoint write was caught unfinished in 10 tries")


def test_sigkill_at_random_moments_loses_at_most_one_interval(tiny_scene, tmp_path, small_config):
    rng = random.Random(SEED)
    run = tmp_path / "run"
    # The run as `train --data --preset` would save it, with a log line every step to measure by.
    save_config(run, small_config("ngp-occ", tiny_scene, STEPS, **{"train.log_every": 1}))
    plan = ["before the first checkpoint", "random", "during a write"] + ["random"] * (1 + int(os.environ.get(
        "PPO_NERF_KILL_SOAK", "0")))
    resumed_from, cut_write = [], None
    for i, when in enumerate(plan):
        err = tmp_path / f"session{i}.err"
        (start_step, start), seen, stale = _newest(run), len(_log(run)), set(unfinished_writes(run))
        resumed_from.append(start_step)
        proc = _launch(run, err)
        try:
            _wait(proc, "training", lambda: any("loss" in r for r in _log(run)[seen:]))
            if when == "during a write":
                cut_write = _stop_inside_a_write(proc, run, stale, rng)
            else:
                time.sleep(rng.uniform(0.1, 0.5) if i == 0 else rng.uniform(0.3, 2.5))
            assert proc.poll() is None, "the run ended before its kill"
            step, _ = _kill_and_check(proc, run, seen, start)
        finally:
            if proc.poll() is None:
                proc.kill()
        text = err.read_text()
        assert "Traceback" not in text, text
        if start_step == 0:
            assert "no checkpoint yet" in text and "starting over from step 0" in text, text
        else:
            assert f"from step-{start_step:09d}.ckpt" in text, text
        if i == 0:
            assert step == 0, "a checkpoint came before the first interval"
        if when == "during a write":
            assert cut_write.is_file(), "the kill did not land in the write"
        if i > 0 and plan[i - 1] == "during a write":
            assert cut_write.name in text and "not used" in text, text
            assert not cut_write.exists() or step == start_step  # the next save removed it

    resumed_from.append(_newest(run)[0])
    # The last session runs to the budget without the held writes: on a loaded machine a write held
    # 0.4 s of every 1 s interval makes the run crawl, and that session is killed by nothing.
    proc = _launch(run, tmp_path / "last.err", pause=0.0)
    assert proc.wait(timeout=300) == 0, (tmp_path / "last.err").read_text()
    assert _newest(run)[0] == STEPS and not unfinished_writes(run)
    assert sorted(p.name for p in (run / "checkpoints").glob("*.json")) == sorted(
        sidecar_path(p).name for p in list_checkpoints(run))
    # config.json lists every session, each from where it truly started (0: started over, not resumed).
    sessions = load_config(run).sessions
    assert [s["from_step"] for s in sessions] == resumed_from
    assert [s["resumed"] for s in sessions] == [x > 0 for x in resumed_from]

    out = tmp_path / "eval.json"
    assert main(["eval", "--run", str(run), "--output", str(out), "--device", "cpu", "--max-views", "1",
                 "--no-images"]) == 0
    assert json.loads(out.read_text())["step"] == STEPS
