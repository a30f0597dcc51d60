"""Stopping and resuming: a run interrupted at step k and resumed ends where an uninterrupted one
does; checkpoints are verified and a corrupt one is passed over; SIGTERM from outside saves and
exits 143; flags that would make it another run are refused."""

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
import torch

from ppo_nerf.checkpoints import list_checkpoints, read_checkpoint, sidecar_path
from ppo_nerf.cli import main
from ppo_nerf.engine.trainer import train
from ppo_nerf.errors import CheckpointError
from ppo_nerf.pipeline import load_config, load_run

STEPS = 24


def _params(run: Path) -> dict:
    return torch.load(list_checkpoints(run)[-1], weights_only=True)["model"]


def _interrupt_at(k: int, signum: int = signal.SIGINT):
    """An on_step callback that sends this process ``signum`` at step ``k``, as a user or a scheduler would."""
    def on_step(step, model):
        if step == k:
            os.kill(os.getpid(), signum)
    return on_step


@pytest.mark.parametrize("name, cull", [("ppo-nerf", False), ("ngp-occ", False), ("ngp-prop", False),
                                        ("ngp-occ", True)])
def test_interrupted_and_resumed_equals_uninterrupted(tiny_scene, tmp_path, small_config, name, cull):
    # the grid refreshes and the PPO agent updates before and after the interruption
    overrides = {"model.sampler.occupancy.update_every": 4, "model.sampler.ppo.occupancy.update_every": 4,
                 "model.sampler.occupancy.warmup_steps": 8, "model.sampler.ppo.occupancy.warmup_steps": 8,
                 "train.checkpoint_every": 5, "model.sampler.ppo.rollout_rays": 64}
    if cull:  # the grid keeps the cells no camera sees empty (--cull-unseen): fine enough that some are
        overrides.update({"model.sampler.occupancy.cull_unseen": True, "model.sampler.occupancy.resolution": 64})
    whole = train(small_config(name, tiny_scene, STEPS, **overrides), tmp_path / "whole", quiet=True)
    assert whole["stopped_by"] == "max_steps"

    first = train(small_config(name, tiny_scene, STEPS, **overrides), tmp_path / "split", quiet=True,
                  on_step=_interrupt_at(11))
    assert first["stopped_by"] == "SIGINT" and first["steps"] == 11
    assert read_checkpoint(list_checkpoints(tmp_path / "split")[-1])["step"] == 11
    cfg = load_config(tmp_path / "split")
    second = train(cfg, tmp_path / "split", quiet=True, resume=True)
    assert second["stopped_by"] == "max_steps" and second["steps"] == STEPS

    a, b = _params(tmp_path / "whole"), _params(tmp_path / "split")
    assert a.keys() == b.keys()
    for k in a:
        if a[k].is_floating_point():
            assert torch.allclose(a[k], b[k], rtol=1e-6, atol=1e-7), k
        else:
            assert torch.equal(a[k], b[k]), k
    sessions = load_config(tmp_path / "split").sessions
    assert [s["from_step"] for s in sessions] == [0, 11] and [s["resumed"] for s in sessions] == [False, True]
    if cull:  # the mask is not saved: the resumed session marked the same cells again
        log = (tmp_path / "split" / "train_log.jsonl").read_text().splitlines()
        unseen = [json.loads(line)["sampler/unseen_fraction"] for line in log if "unseen_fraction" in line]
        assert len(unseen) == 2 and unseen[0] == unseen[1] > 0


def test_checkpoint_holds_the_training_state_and_its_sidecar(tiny_scene, tmp_path, small_config):
    train(small_config("ppo-nerf", tiny_scene, 4), tmp_path / "run", quiet=True)
    path = list_checkpoints(tmp_path / "run")[-1]
    state = torch.load(path, weights_only=True)  # the weights_only contract holds with optimizer state
    ts = state["train_state"]
    assert ts["progress"]["step"] == 4 and "state" in ts["optimizer"] and "optimizer" in ts["agent"]
    assert {"torch", "python", "numpy"} <= set(ts["rng"])
    side = json.loads(sidecar_path(path).read_text())
    assert side["step"] == 4 and side["bytes"] == path.stat().st_size and len(side["sha256"]) == 64
    assert side["resumable"] is True


def test_a_truncated_checkpoint_is_named_and_resume_falls_back(tiny_scene, tmp_path, small_config, capsys):
    run = tmp_path / "run"
    train(small_config("ngp-occ", tiny_scene, 10, **{"train.checkpoint_every": 5}), run, quiet=True)
    ckpts = list_checkpoints(run)
    assert [p.name for p in ckpts] == ["step-000000005.ckpt", "step-000000010.ckpt"]
    data = ckpts[-1].read_bytes()
    ckpts[-1].write_bytes(data[: len(data) // 2])  # a disk that filled up, a copy cut short
    with pytest.raises(CheckpointError, match="step-000000010.ckpt: truncated or corrupt"):
        load_run(run, torch.device("cpu"))
    code = main(["eval", "--run", str(run), "--output", str(tmp_path / "e.json"), "--device", "cpu"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and "step-000000010.ckpt" in err[0]

    code = main(["train", "--resume", str(run), "--max-steps", "12", "--device", "cpu"])
    err = capsys.readouterr().err
    assert code == 0
    assert "step-000000010.ckpt" in err and "trying the previous checkpoint" in err
    assert "resuming" in err and "step-000000005.ckpt" in err
    assert read_checkpoint(list_checkpoints(run)[-1])["step"] == 12


def test_a_corrupt_byte_is_caught_by_the_checksum(tiny_scene, tmp_path, small_config):
    run = tmp_path / "run"
    train(small_config("ngp-uniform", tiny_scene, 2), run, quiet=True)
    path = list_checkpoints(run)[-1]
    data = bytearray(path.read_bytes())
    data[len(data) // 2] ^= 0xFF
    path.write_bytes(bytes(data))
    with pytest.raises(CheckpointError, match="SHA-256"):
        read_checkpoint(path)


def test_keep_every_pins_checkpoints(tiny_scene, tmp_path, small_config):
    run = tmp_path / "run"
    train(small_config("ngp-uniform", tiny_scene, 12, **{"train.checkpoint_every": 2, "train.keep_every": 4}), run,
          quiet=True)
    assert [int(p.stem.split("-")[1]) for p in list_checkpoints(run)] == [4, 8, 10, 12]
    assert all(sidecar_path(p).is_file() for p in list_checkpoints(run))
    assert len(list((run / "checkpoints").glob("*.json"))) == 4


@pytest.mark.parametrize("flags, words", [
    (["--preset", "ngp-uniform"], "not --preset"),
    (["--seed", "3"], "--seed"),
    (["--downscale", "2"], "--downscale"),
    (["--coarse-to-fine", "0.5"], "--coarse-to-fine"),
    (["--color-basis", "opponent"], "--color-basis"),
    (["--chroma-loss", "3"], "--chroma-loss"),
    (["--overwrite"], "--overwrite"),
    (["--data", "/elsewhere"], "not --data"),
])
def test_resume_refuses_another_run(tiny_scene, tmp_path, small_config, capsys, flags, words):
    run = tmp_path / "run"
    train(small_config("ngp-occ", tiny_scene, 2), run, quiet=True)
    code = main(["train", "--resume", str(run), *flags])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1 and words in err[0], err


def test_resume_of_a_run_without_training_state_says_so(tiny_scene, tmp_path, small_config, capsys):
    run = tmp_path / "run"
    train(small_config("ngp-occ", tiny_scene, 2), run, quiet=True)
    path = list_checkpoints(run)[-1]
    state = torch.load(path, weights_only=True)
    del state["train_state"]  # as a checkpoint written before resumable checkpoints
    torch.save(state, path)
    sidecar_path(path).unlink()
    code = main(["train", "--resume", str(run)])
    err = capsys.readouterr().err
    assert code == 2 and "no usable checkpoint" in err and "train_state" in err


def _start(cmd):
    return subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            env={**os.environ, "PYTHONUNBUFFERED": "1"})


def _wait_for_log_lines(proc, log: Path, n: int, timeout: float = 180) -> None:
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline and not (log.is_file() and len(log.read_text().splitlines()) >= n):
        assert proc.poll() is None, proc.communicate()
        time.sleep(0.2)
    assert log.is_file(), "training did not start"


def _stop(proc, *signals, gap: float = 0.0) -> tuple[str, float]:
    t = time.monotonic()
    try:
        for s in signals:
            proc.send_signal(s)
            time.sleep(gap)
        _, err = proc.communicate(timeout=30)
    finally:
        if proc.poll() is None:
            proc.kill()
    return err, time.monotonic() - t


def test_sigterm_from_outside_saves_and_exits_143_and_a_second_one_exits_at_once(tiny_scene, tmp_path):
    run = tmp_path / "run"
    log = run / "train_log.jsonl"
    proc = _start([sys.executable, "-m", "ppo_nerf", "train", "--data", str(tiny_scene), "--preset", "ngp-uniform",
                   "--max-steps", "1000000", "--log2-hashmap-size", "12", "--device", "cpu", "--output", str(run)])
    _wait_for_log_lines(proc, log, 1)
    err, took = _stop(proc, signal.SIGTERM)
    assert proc.returncode == 143, err
    assert took < 10, took
    assert "--resume" in err and "SIGTERM" in err
    first = list_checkpoints(run)[-1]
    state = read_checkpoint(first)
    assert state["step"] >= 1 and "train_state" in state
    assert json.loads((run / "train_summary.json").read_text())["stopped_by"] == "SIGTERM"

    # Resumed, then two signals in a row: out at once, and the checkpoint of the first session intact.
    lines = len(log.read_text().splitlines())
    proc = _start([sys.executable, "-m", "ppo_nerf", "train", "--resume", str(run), "--device", "cpu"])
    _wait_for_log_lines(proc, log, lines + 1)
    err, took = _stop(proc, signal.SIGTERM, signal.SIGTERM, gap=0.01)
    assert proc.returncode == 143, err
    assert took < 10, took
    assert read_checkpoint(first)["step"] == state["step"]
    for path in list_checkpoints(run):  # whatever the second session got to write is complete
        read_checkpoint(path)
