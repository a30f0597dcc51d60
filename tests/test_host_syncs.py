"""Host syncs and aten ops per training step, counted on the CPU by a dispatch mode (benchmarks/host_syncs.py).

On a GPU each host sync drains the kernel queue, so a step is only as fast as its syncs allow. The
targets (issue "GPU-ready"): ngp-occ at most 8 syncs a step; ppo-nerf, its PPO updates included,
at most 15 syncs and 2,500 aten ops. The whole ``train`` of a long and a short run is counted and
their difference divided by the steps between, so the grid refresh (every 16 steps) and the PPO
update (every 2) weigh as they do in a run.
"""

import sys
from pathlib import Path

import pytest
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "benchmarks"))
from host_syncs import SyncCounter, per_step  # noqa: E402

TARGETS = {"ngp-occ": (8, None), "ppo-nerf": (15, 2500)}
"""Preset: (most host syncs, most aten ops) per training step."""


@pytest.mark.parametrize("name", sorted(TARGETS))
def test_training_step_host_syncs_within_target(tiny_scene, small_config, name):
    r = per_step(lambda steps: small_config(name, tiny_scene, steps), short=4, long=20)
    max_syncs, max_ops = TARGETS[name]
    assert r["syncs_per_step"] <= max_syncs, r
    if max_ops is not None:
        assert r["ops_per_step"] <= max_ops, r


def test_the_counter_sees_each_kind_of_sync():
    """What the counter calls a sync: a scalar read, a data-sized output, a mask index, a host copy."""
    x = torch.arange(10.0)
    counter = SyncCounter()
    with counter.counting_host_copies():
        float(x.sum())
        x.nonzero()
        x[x > 3]
        x.tolist()
        torch.bincount(x.long())
        x[torch.tensor([1, 2])]  # an index of known size: no sync
        torch.zeros(4).scatter_add_(0, torch.tensor([0, 1]), torch.ones(2))
    assert counter.syncs == 5, counter.syncs_by_op
    assert set(counter.syncs_by_op) == {"_local_scalar_dense", "nonzero", "index[bool mask]", "Tensor.tolist",
                                        "bincount"}
