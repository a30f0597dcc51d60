"""The occupancy grid's walk on one trained field: the C++ walk against its torch reference, and the
whole sampler (walk, early termination) as a training step calls it.

    python benchmarks/occupancy_walk.py --run RUN [--rays 5500] [--rounds 20] --output OUT.json

Loads a run trained with an occupancy grid, draws ``--rays`` random training pixels' rays each round
(a training batch's size), and times, interleaved round by round: ``march_reference`` (the dense
(R, 192) candidates in torch ops), the C++ ``march`` (samplers/occupancy_march.py), and the grid's
sampler in training mode (the walk, then early termination on the packed candidates, its density
evaluations included). Reports the medians, the candidates a ray (the grid's occupied intervals) and
the samples a ray kept after early termination. Run from the folder the run was trained from (its
data path is stored as given).
"""

from __future__ import annotations

import argparse
import json
import statistics
import time
from pathlib import Path

import torch

from ppo_nerf.bench.machine import machine_info
from ppo_nerf.data.dataset import load_dataset
from ppo_nerf.engine.pixels import PixelSampler
from ppo_nerf.pipeline import load_run
from ppo_nerf.samplers import occupancy_march
from ppo_nerf.samplers.bins import bin_shift


def timed(fn) -> tuple[float, object]:
    t0 = time.perf_counter()
    out = fn()
    return time.perf_counter() - t0, out


def main() -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--run", required=True, help="a run folder trained with an occupancy grid")
    p.add_argument("--rays", type=int, default=5500, help="rays a round (a lego training batch is ~5,500)")
    p.add_argument("--rounds", type=int, default=20)
    p.add_argument("--output", required=True)
    args = p.parse_args()

    torch.manual_seed(0)
    cfg, model, step, _ = load_run(Path(args.run), torch.device("cpu"))
    if model.grid is None:
        raise SystemExit(f"{args.run}: this run's preset has no occupancy grid")
    pixels = PixelSampler(load_dataset(cfg.data, "train", cfg.downscale), torch.device("cpu"))
    sampler = model.sampler.train()  # training mode: jittered bins, as a training step draws them
    n_bins = sampler.cfg.n_bins
    times = {"reference walk": [], "C++ walk": [], "sampler (walk + early termination)": []}
    candidates, kept = [], []
    print(f"C++ walk: {'built' if occupancy_march.fast_path_applies(pixels(1, model.space)[0]) else 'not used'}"
          f" ({occupancy_march.EXTENSION.error or 'ok'})")
    with torch.no_grad():
        for i in range(args.rounds + 2):  # the first two rounds warm up
            rays, _ = pixels(args.rays, model.space)
            shift = bin_shift(rays, True)
            t_ref, ref = timed(lambda: occupancy_march.march_reference(rays, n_bins, shift, model.grid))
            t_cpp, _ = timed(lambda: occupancy_march.march(rays, n_bins, True, model.grid))
            t_all, samples = timed(lambda: sampler.sample(rays, density_fn=model.density_fn))
            if i >= 2:
                for name, t in zip(times, (t_ref, t_cpp, t_all)):
                    times[name].append(1000 * t)
                candidates.append(len(ref) / len(rays))
                kept.append(len(samples) / len(rays))
    medians = {name: statistics.median(v) for name, v in times.items()}
    for name, ms in medians.items():
        print(f"{name:36s} {ms:8.2f} ms")
    print(f"candidates a ray {statistics.median(candidates):.1f} of {n_bins}; kept after early termination "
          f"{statistics.median(kept):.1f}")
    report = {"command": "python benchmarks/occupancy_walk.py --run RUN --rays %d --rounds %d" % (args.rays, args.rounds),
              "run": Path(args.run).name, "method": cfg.method, "step": step, "rays": args.rays, "rounds": args.rounds,
              "n_bins": n_bins, "ms_median": medians, "ms_all": times,
              "candidates_per_ray": statistics.median(candidates), "kept_per_ray": statistics.median(kept),
              "machine": machine_info(), "torch": torch.__version__, "threads": torch.get_num_threads()}
    Path(args.output).write_text(json.dumps(report, indent=2) + "\n")


if __name__ == "__main__":
    main()
