"""Count aten ops and host syncs per training step, on the CPU (issue: GPU-ready).

A host sync is an op after which the CPU must wait for the device: on a GPU it drains the queue of
kernels, so a step with many of them leaves the GPU idle. They can be counted on any machine, by a
dispatch mode that sees every aten op the Python side launches:

- ``_local_scalar_dense`` (``.item()``, ``float()``, ``int()``, ``bool()`` of a tensor);
- ops whose output size depends on the data: ``nonzero``, boolean-mask ``index``/``index_put_``,
  ``masked_select``, ``unique``, ``repeat_interleave`` without ``output_size``, ``bincount``;
- ``Tensor.tolist()``, ``.numpy()`` and ``.cpu()``, which copy to the host (they launch no aten op
  on a CPU tensor, so they are counted by wrapping the methods while counting).

The count per step is taken as the issue took it: the whole ``train`` of a long and a short run
on the same scene, their difference divided by the steps between them, so periodic work (the grid
refresh, the PPO update, log lines) is spread over the steps as it is in a run.

    python benchmarks/host_syncs.py                      # ngp-occ, ppo-nerf and nerf, preset sizes
    python benchmarks/host_syncs.py --presets ppo-nerf --show 15 --out docs/results/host_syncs.json
"""

from __future__ import annotations

import argparse
import collections
import contextlib
import json
import sys
import tempfile
from pathlib import Path
from typing import Callable

import torch
from torch.utils._python_dispatch import TorchDispatchMode

SYNC_OPS = {"_local_scalar_dense", "nonzero", "masked_select", "bincount", "unique", "_unique",
            "_unique2", "unique_dim", "unique_consecutive", "is_nonzero", "equal", "argwhere"}
"""aten ops (overload packet names) that always wait for the device."""
BOOL_INDEX_OPS = {"index", "index_put", "index_put_", "_index_put_impl_"}
"""Indexing ops that sync when an index is a boolean mask (the output size is the mask's count)."""
HOST_COPIES = ("tolist", "numpy", "cpu")
"""Tensor methods that copy to the host: a sync on a GPU, invisible to the dispatcher on a CPU."""


class SyncCounter(TorchDispatchMode):
    """Counts every aten op and every host sync while active; ``syncs_by_op`` says which ops synced,
    ``sites`` (with ``trace=True``) where in the project's code each sync came from."""

    def __init__(self, trace: bool = False):
        super().__init__()
        self.ops = 0
        self.syncs = 0
        self.syncs_by_op: collections.Counter = collections.Counter()
        self.sites: collections.Counter = collections.Counter()
        self.op_sites: collections.Counter = collections.Counter()
        self.trace = trace

    def _sync(self, name: str) -> None:
        self.syncs += 1
        self.syncs_by_op[name] += 1
        if self.trace:
            self.sites[(name, _project_site())] += 1

    def __torch_dispatch__(self, func, types, args=(), kwargs=None):
        kwargs = kwargs or {}
        self.ops += 1
        name = func.overloadpacket.__name__
        if self.trace:
            self.op_sites[_project_site()] += 1
        if name in SYNC_OPS:
            self._sync(name)
        elif name == "repeat_interleave" and kwargs.get("output_size") is None and isinstance(args[0], torch.Tensor) \
                and (len(args) < 2 or isinstance(args[1], torch.Tensor)):
            self._sync(name)
        elif name in BOOL_INDEX_OPS and len(args) > 1 and any(
                isinstance(i, torch.Tensor) and i.dtype in (torch.bool, torch.uint8) for i in (args[1] or ())):
            self._sync(f"{name}[bool mask]")
        return func(*args, **kwargs)

    @contextlib.contextmanager
    def counting_host_copies(self):
        originals = {m: getattr(torch.Tensor, m) for m in HOST_COPIES}

        def wrap(method, original):
            def counted(tensor, *a, **k):
                self._sync(f"Tensor.{method}")
                return original(tensor, *a, **k)
            return counted
        try:
            for m, original in originals.items():
                setattr(torch.Tensor, m, wrap(m, original))
            with self:
                yield self
        finally:
            for m, original in originals.items():
                setattr(torch.Tensor, m, original)


def _project_site() -> str:
    """The innermost frame in the project's own code (src/ppo_nerf), as file:line function."""
    frame = sys._getframe(2)
    while frame is not None:
        path = frame.f_code.co_filename
        if "ppo_nerf" in path and "host_syncs" not in path:
            return f"{path.split('ppo_nerf/')[-1]}:{frame.f_lineno} {frame.f_code.co_name}"
        frame = frame.f_back
    return "?"


def quiet_clock(cfg):
    """``cfg`` made clock-free for counting: no validation or checkpoint by time during the run (their
    count would depend on the clock), one log line per 50 steps as a preset's run has."""
    cfg.train.val_every_seconds = 1e9
    cfg.train.checkpoint_seconds = 0.0
    cfg.train.checkpoint_every = 0
    cfg.train.log_every = 50
    return cfg


def preset_config(preset_name: str, data: Path) -> Callable[[int], object]:
    """``steps -> config``: the preset at its own sizes on ``data``, on the CPU."""
    from ppo_nerf.configs import preset

    def make(steps: int):
        cfg = preset(preset_name)
        cfg.data, cfg.device = str(data), "cpu"
        cfg.train.max_steps = steps
        return cfg
    return make


def count_run(cfg, trace: bool = False) -> SyncCounter:
    """Ops and syncs of one whole ``train`` of ``cfg`` (setup, steps and finish) in a scratch folder."""
    from ppo_nerf.engine.trainer import train

    counter = SyncCounter(trace=trace)
    with tempfile.TemporaryDirectory() as run, counter.counting_host_copies():
        train(cfg, Path(run), quiet=True)
    return counter


def per_step(make_config: Callable[[int], object], short: int = 10, long: int = 40, trace: bool = False) -> dict:
    """Ops and syncs per step: (long run - short run) / (long - short) of ``make_config(steps)``, made
    clock-free (``quiet_clock``), with the syncs by op and (``trace``) the sites that sync most."""
    a = count_run(quiet_clock(make_config(short)), trace)
    b = count_run(quiet_clock(make_config(long)), trace)
    n = long - short
    by_op = {k: (b.syncs_by_op[k] - a.syncs_by_op[k]) / n for k in b.syncs_by_op | a.syncs_by_op}
    sites = {f"{op} at {site}": (b.sites[(op, site)] - a.sites[(op, site)]) / n for op, site in b.sites | a.sites}
    op_sites = {site: (b.op_sites[site] - a.op_sites[site]) / n for site in b.op_sites | a.op_sites}
    return {"steps": [short, long], "ops_per_step": (b.ops - a.ops) / n,
            "op_sites": {k: v for k, v in sorted(op_sites.items(), key=lambda kv: -kv[1]) if v},
            "syncs_per_step": (b.syncs - a.syncs) / n,
            "syncs_by_op": {k: v for k, v in sorted(by_op.items(), key=lambda kv: -kv[1]) if v},
            "sites": {k: v for k, v in sorted(sites.items(), key=lambda kv: -kv[1]) if v}}


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--presets", nargs="+", default=["ngp-occ", "ppo-nerf", "nerf"])
    ap.add_argument("--short", type=int, default=10, help="steps of the short run")
    ap.add_argument("--long", type=int, default=40, help="steps of the long run")
    ap.add_argument("--show", type=int, default=0, help="print the N sites that sync most")
    ap.add_argument("--out", type=Path, help="write the results as JSON here")
    args = ap.parse_args()
    from ppo_nerf.data.scene_generator import make_scene

    with tempfile.TemporaryDirectory() as tmp:
        scene = make_scene(Path(tmp) / "scene", n_train=24, n_val=2, n_test=2, resolution=64, seed=0)
        results = []
        for name in args.presets:
            r = {"preset": name, **per_step(preset_config(name, scene), args.short, args.long, trace=args.show > 0)}
            print(f"{name}: {r['ops_per_step']:.0f} aten ops, {r['syncs_per_step']:.1f} host syncs per step")
            for site, n in list(r["sites"].items())[:args.show]:
                print(f"  {n:7.2f}  {site}")
            for site, n in list(r["op_sites"].items())[:args.show]:
                print(f"  {n:7.1f} ops  {site}")
            if not args.show:
                r.pop("sites"), r.pop("op_sites")
            results.append(r)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({"torch": torch.__version__, "command": " ".join(sys.argv),
                                        "results": results}, indent=2) + "\n")


if __name__ == "__main__":
    main()
