"""Data-parallel training with two CPU processes (gloo, torchrun's standalone rendezvous on
loopback): one model on both ranks, the loss going down, rank 0 alone writing the run, and
checkpoints that move between a 2-rank and a 1-rank run both ways."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

from ppo_nerf import collectives
from ppo_nerf.bench.records import read_jsonl
from ppo_nerf.checkpoints import list_checkpoints, read_checkpoint
from ppo_nerf.engine import distributed
from ppo_nerf.engine.trainer import train
from ppo_nerf.pipeline import load_config

WORKER = Path(__file__).resolve().parent / "distributed_worker.py"
# The grid refreshes (all cells, then a share) and the PPO agent updates several times in the run.
OVERRIDES = {"model.sampler.occupancy.update_every": 4, "model.sampler.ppo.occupancy.update_every": 4,
             "model.sampler.occupancy.warmup_steps": 8, "model.sampler.ppo.occupancy.warmup_steps": 8,
             "model.sampler.ppo.rollout_rays": 64, "train.checkpoint_every": 10}


def torchrun(tmp_path: Path, spec: dict, nproc: int = 2) -> list[dict]:
    """Runs the worker on ``nproc`` ranks; returns what each rank reported."""
    out = tmp_path / f"out-{len(list(tmp_path.glob('out-*')))}"
    out.mkdir()
    spec = {**spec, "out": str(out)}
    (out / "spec.json").write_text(json.dumps(spec))
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": os.pathsep.join(sys.path)}
    cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
           str(WORKER), str(out / "spec.json")]
    proc = subprocess.run(cmd, capture_output=True, text=True, timeout=600, env=env)
    assert proc.returncode == 0, proc.stdout[-3000:] + proc.stderr[-3000:]
    return [{**json.loads((out / f"rank{r}_writes.json").read_text()),
             "state": torch.load(out / f"rank{r}.pt", weights_only=True)} for r in range(nproc)]


def assert_same_model(a: dict, b: dict) -> None:
    assert a.keys() == b.keys()
    for k in a:
        assert torch.equal(a[k], b[k]), f"{k} differs between the ranks"


def test_two_ranks_train_one_model_and_rank0_writes(tiny_scene, tmp_path):
    run = tmp_path / "run"
    ranks = torchrun(tmp_path, {"preset": "ppo-nerf", "scene": str(tiny_scene), "run": str(run), "steps": 60,
                                "overrides": OVERRIDES})
    # field, occupancy grid, actor and critic: one model
    assert_same_model(ranks[0]["state"], ranks[1]["state"])
    assert any(k.startswith("agent.actor") for k in ranks[0]["state"])

    assert ranks[1]["writes"] == [], "rank 1 wrote into the run folder"
    assert ranks[0]["writes"], "rank 0 wrote nothing"
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["world_size"] == 2 and summary["steps"] == 60 and summary["stopped_by"] == "max_steps"
    log = [r for r in read_jsonl(run / "train_log.jsonl") if "loss" in r]
    assert [r["step"] for r in log] == [1] + list(range(5, 61, 5)), "one log line per logged step (rank 0's)"
    assert log[-1]["loss"] < 0.8 * log[0]["loss"], [r["loss"] for r in log]
    assert ranks[0]["summary"]["rays_per_second"] == pytest.approx(summary["rays_per_second"])
    assert load_config(run).sessions[-1]["world_size"] == 2

    # the 2-rank checkpoint is an ordinary one: it resumes in one process
    ckpt = read_checkpoint(list_checkpoints(run)[-1])
    assert ckpt["step"] == 60
    assert_same_model(ckpt["model"], ranks[0]["state"])
    cfg = load_config(run)
    cfg.train.max_steps = 66
    again = train(cfg, run, quiet=True, resume=True)
    assert again["steps"] == 66 and again["world_size"] == 1 and again["stopped_by"] == "max_steps"


def test_one_rank_checkpoint_resumes_on_two(tiny_scene, tmp_path, small_config):
    run = tmp_path / "run"
    first = train(small_config("ngp-occ", tiny_scene, 12, **OVERRIDES), run, quiet=True)
    assert first["world_size"] == 1
    ranks = torchrun(tmp_path, {"run": str(run), "steps": 24, "resume": True})
    assert_same_model(ranks[0]["state"], ranks[1]["state"])
    summary = json.loads((run / "train_summary.json").read_text())
    assert summary["steps"] == 24 and summary["world_size"] == 2
    assert [s["world_size"] for s in load_config(run).sessions] == [1, 2]


def test_single_process_collectives_are_no_ops():
    t = torch.arange(6.0).reshape(3, 2)
    assert not collectives.active() and collectives.world_size() == 1 and collectives.is_main()
    assert collectives.gather_rows(t) is t
    assert torch.equal(collectives.my_share(t), t)
    assert torch.equal(collectives.all_reduce_(t.clone(), "max"), t)
    assert distributed.rank0_clock(3.5, None) == (3.5, None)
    assert distributed.global_step_stats(0.25, True, 100, 10) == (0.25, True, 100, 10)


def test_environment_and_backend(monkeypatch):
    monkeypatch.setenv("RANK", "1")
    monkeypatch.setenv("WORLD_SIZE", "4")
    monkeypatch.setenv("LOCAL_RANK", "1")
    world = distributed.from_environment()
    assert (world.rank, world.world_size, world.local_rank, world.is_main) == (1, 4, 1, False)
    assert distributed.backend_for(torch.device("cpu")) == "gloo"
    assert distributed.backend_for(torch.device("cuda", 0)) == "nccl"
    monkeypatch.setenv("WORLD_SIZE", "two")
    with pytest.raises(Exception, match="WORLD_SIZE"):
        distributed.from_environment()
