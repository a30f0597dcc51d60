"""Where the time of one training step goes, per preset, on the CPU (issue: the CPU step at the machine's limit).

Builds the trainer as ``ppo-nerf train`` does, takes ``--warmup`` steps (the occupancy grid and the
batch size settle), then times ``--steps`` steps of ``Trainer.train_step`` with each part of the
step wrapped in a timer that counts its own time only (a part called inside another is taken out of
the outer one's):

- rays: drawing the batch of pixels and their rays (``PixelSampler``);
- sampler: the sampler's ``sample_train`` (the grid walk, the PPO policy's forward, proposal networks),
  less the field evaluations it makes;
- field forward: the hash grid and both MLPs (``field.forward`` / ``field.density``);
- render + loss: the rest of the step's forward (``FieldStep``): compositing, the losses;
- backward: ``loss.backward()``;
- Adam: the optimiser's step;
- grid refresh / PPO update: the occupancy grid's ``update`` and the agent's ``update``;
- rest: the step's host read, the batch size, bookkeeping.

On a CPU the wall clock of each part is its cost (no queue to drain). Then one more pass of the same
steps under ``torch.profiler`` lists the aten ops with the most self time.

    python benchmarks/step_profile.py --data ../shared/data/lego --downscale 4 --presets ngp-occ ppo-nerf \\
        --out docs/results/step_profile_lego.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

import torch

from ppo_nerf.cli import make_parser
from ppo_nerf.commands import build_train_config
from ppo_nerf.engine import distributed
from ppo_nerf.engine.trainer import Trainer

sys.path.insert(0, str(Path(__file__).resolve().parent))
from buddha_poses import cpu_model  # noqa: E402

PARTS = ("rays", "sampler", "field forward", "render + loss", "backward", "Adam", "grid refresh", "PPO update", "rest")


class PartTimer:
    """Self time per part: a part's time less that of the parts called inside it."""

    def __init__(self):
        self.seconds: dict[str, float] = defaultdict(float)
        self.stack: list[list] = []

    def wrap(self, name: str, fn):
        def timed(*args, **kwargs):
            self.stack.append([time.perf_counter(), 0.0])
            try:
                return fn(*args, **kwargs)
            finally:
                t0, inner = self.stack.pop()
                took = time.perf_counter() - t0
                self.seconds[name] += took - inner
                if self.stack:
                    self.stack[-1][1] += took
        return timed


def make_trainer(data: str, preset: str, downscale: int, run_dir: Path, world, device) -> Trainer:
    args = make_parser().parse_args(["train", "--data", data, "--preset", preset, "--downscale", str(downscale),
                                     "--device", "cpu", "--output", str(run_dir)])
    return Trainer(build_train_config(args), run_dir, world, device, quiet=True, resume=False)


class TimedPixels:
    """The trainer's PixelSampler with its draws timed as "rays"; everything else passed through."""

    def __init__(self, pixels, timer: PartTimer):
        self._pixels = pixels
        self._draw = timer.wrap("rays", pixels.__call__)
        self.depth_rays = timer.wrap("rays", pixels.depth_rays)

    def __call__(self, *args, **kwargs):
        return self._draw(*args, **kwargs)

    def __getattr__(self, name):
        return getattr(self._pixels, name)


def instrument(trainer: Trainer, timer: PartTimer) -> None:
    model = trainer.model
    trainer.pixels = TimedPixels(trainer.pixels, timer)
    model.sampler.sample_train = timer.wrap("sampler", model.sampler.sample_train)
    model.field.forward = timer.wrap("field forward", model.field.forward)
    model.field.density = timer.wrap("field forward", model.field.density)
    trainer.step_fn = timer.wrap("render + loss", trainer.step_fn)
    trainer.optimizer.step = timer.wrap("Adam", trainer.optimizer.step)
    if model.grid is not None:
        model.grid.update = timer.wrap("grid refresh", model.grid.update)
    if model.agent is not None:
        model.agent.update = timer.wrap("PPO update", model.agent.update)


def profile_preset(data: str, preset: str, downscale: int, warmup: int, steps: int, top: int) -> dict:
    with tempfile.TemporaryDirectory() as tmp, distributed.session("cpu") as (world, device):
        trainer = make_trainer(data, preset, downscale, Path(tmp) / "run", world, device)
        for _ in range(warmup):
            trainer.train_step()
        timer = PartTimer()
        instrument(trainer, timer)
        backward = torch.Tensor.backward
        torch.Tensor.backward = timer.wrap("backward", backward)
        rays = samples = 0
        try:
            t0 = time.perf_counter()
            for _ in range(steps):
                stats = timer.wrap("rest", trainer.train_step)()
                rays, samples = rays + stats.n_rays, samples + stats.n_samples
            total = time.perf_counter() - t0
        finally:
            torch.Tensor.backward = backward
        parts = dict(timer.seconds)  # the profiled pass below runs through the same wrappers
        with torch.profiler.profile(activities=[torch.profiler.ProfilerActivity.CPU]) as prof:
            for _ in range(steps):
                trainer.train_step()
        ops = sorted(prof.key_averages(), key=lambda e: e.self_cpu_time_total, reverse=True)
        op_total = sum(e.self_cpu_time_total for e in ops)
        return {"preset": preset, "steps": steps, "warmup_steps": warmup, "seconds": total,
                "ms_per_step": 1000 * total / steps, "rays_per_second": rays / total,
                "samples_per_ray": samples / max(rays, 1), "rays_per_step": rays / steps,
                "parts_ms_per_step": {k: 1000 * parts.get(k, 0.0) / steps for k in PARTS},
                "parts_share": {k: parts.get(k, 0.0) / total for k in PARTS},
                "top_ops_profiled": [{"op": e.key, "self_ms_per_step": e.self_cpu_time_total / 1000 / steps,
                                      "share": e.self_cpu_time_total / op_total, "calls_per_step": e.count / steps}
                                     for e in ops[:top]]}


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", required=True)
    ap.add_argument("--downscale", type=int, default=1)
    ap.add_argument("--presets", nargs="+", default=["ngp-occ", "ppo-nerf"])
    ap.add_argument("--warmup", type=int, default=20)
    ap.add_argument("--steps", type=int, default=30)
    ap.add_argument("--top", type=int, default=12, help="aten ops listed")
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    rows = [profile_preset(args.data, p, args.downscale, args.warmup, args.steps, args.top) for p in args.presets]
    for r in rows:
        parts = ", ".join(f"{k} {v:.0f}" for k, v in r["parts_ms_per_step"].items() if v >= 0.5)
        print(f"{r['preset']}: {r['ms_per_step']:.0f} ms/step, {r['rays_per_second']:,.0f} rays/s, "
              f"{r['samples_per_ray']:.1f} samples/ray; ms per step: {parts}")
        for o in r["top_ops_profiled"][:8]:
            print(f"    {o['op']:40s} {o['self_ms_per_step']:7.1f} ms  {100 * o['share']:4.1f} %")
    cpu = cpu_model()
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps({
        "command": "python benchmarks/step_profile.py " + " ".join(
            "DATA" if a == args.data else a for a in (argv if argv is not None else sys.argv[1:])),
        "data": Path(args.data).name, "downscale": args.downscale, "machine": f"{cpu}, {os.cpu_count()} CPUs",
        "torch": torch.__version__, "threads": torch.get_num_threads(), "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
