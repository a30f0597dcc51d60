"""Data-parallel training on one machine: global training rays per second with 1 and with N
processes, measured in one run, plus what the gradient all-reduce costs and how sparse the hash
table's gradient is.

    python benchmarks/distributed_throughput.py --data ../shared/data/lego [--preset ngp-occ]
        [--downscale 4] [--steps 60] [--rounds 3] [--nproc 2] [--run RUN] --output JSON

- throughput: `ppo-nerf train` for --steps steps, in one process and under
  `torchrun --standalone --nproc_per_node N`, alternating, --rounds times each; the global rays per
  second from each run's train_summary.json; medians and their ratio. torchrun gives each rank one
  thread (OMP_NUM_THREADS=1) where the environment sets none; the 1-process run uses torch's default.
- allreduce: gloo (NCCL with --device cuda) all-reduce of the field's gradients (the hash table at T=2^19 and 2^15, the MLPs)
  between N processes on loopback, median of 10 after 2 warm-ups.
- touched rows: the share of hash-table rows with a non-zero gradient after one training step at the
  preset's batch (a fresh field, and with --run a trained one): what a row-sparse all-reduce would send.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import socket
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch
import torch.distributed as dist
import torch.multiprocessing as mp


def free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


# ---------------------------------------------------------------- throughput
def train_once(args, nproc: int, out: Path) -> dict:
    train = ["train", "--data", str(args.data), "--preset", args.preset, "--downscale", str(args.downscale),
             "--max-steps", str(args.steps), "--device", args.device, "--seed", "0", "--output", str(out), "--overwrite"]
    if nproc == 1:
        cmd = [sys.executable, "-m", "ppo_nerf"] + train
    else:
        cmd = [sys.executable, "-m", "torch.distributed.run", "--standalone", f"--nproc_per_node={nproc}",
               "-m", "ppo_nerf"] + train
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise SystemExit(f"{' '.join(cmd)} failed ({proc.returncode}):\n{proc.stderr[-2000:]}")
    s = json.loads((out / "train_summary.json").read_text())
    return {"nproc": nproc, "world_size": s.get("world_size", 1), "steps": s["steps"],
            "train_seconds": s["train_seconds"], "rays_per_second": s["rays_per_second"], "wall_seconds": wall}


def throughput(args) -> dict:
    runs = []
    with tempfile.TemporaryDirectory() as tmp:
        for r in range(args.rounds):
            for nproc in (1, args.nproc):
                rec = train_once(args, nproc, Path(tmp) / f"n{nproc}")
                rec["round"] = r
                runs.append(rec)
                print(f"round {r}: {nproc} process(es): {rec['rays_per_second']:.0f} rays/s "
                      f"({rec['steps']} steps in {rec['train_seconds']:.1f} s)", flush=True)
    med = {n: statistics.median(x["rays_per_second"] for x in runs if x["nproc"] == n) for n in (1, args.nproc)}
    return {"runs": runs, "median_rays_per_second": {str(k): v for k, v in med.items()},
            "ratio": med[args.nproc] / med[1]}


# ---------------------------------------------------------------- all-reduce
def _allreduce_worker(rank: int, world: int, port: int, sizes: dict, reps: int, queue, cuda: bool) -> None:
    os.environ.setdefault("OMP_NUM_THREADS", "1")
    device = torch.device("cuda", rank) if cuda else torch.device("cpu")
    if cuda:
        torch.cuda.set_device(device)
    dist.init_process_group("nccl" if cuda else "gloo", init_method=f"tcp://127.0.0.1:{port}", rank=rank,
                            world_size=world)
    out = {}
    for name, n in sizes.items():
        t = torch.randn(n, device=device)
        times = []
        for i in range(reps + 2):
            dist.barrier()
            t0 = time.perf_counter()
            dist.all_reduce(t)
            if cuda:
                torch.cuda.synchronize(device)
            if i >= 2:
                times.append(time.perf_counter() - t0)
        out[name] = {"floats": n, "mib": n * 4 / 2 ** 20, "median_ms": 1e3 * statistics.median(times)}
    if rank == 0:
        queue.put(out)
    dist.destroy_process_group()


def allreduce(nproc: int, cuda: bool = False) -> dict:
    from ppo_nerf.encodings.hash_grid import HashGridConfig
    from ppo_nerf.encodings.hash_grid_reference import compute_layout

    sizes = {}
    for log2 in (19, 15):
        lay = compute_layout(HashGridConfig(log2_hashmap_size=log2))
        sizes[f"hash_table_T2^{log2}"] = lay.n_rows * lay.n_features
    sizes["mlps"] = (32 * 64 + 64) + (64 * 16 + 16) + (32 * 64 + 64) + (64 * 64 + 64) + (64 * 3 + 3)
    ctx = mp.get_context("spawn")
    queue = ctx.Queue()
    port = free_port()
    procs = [ctx.Process(target=_allreduce_worker, args=(r, nproc, port, sizes, 10, queue, cuda)) for r in range(nproc)]
    for p in procs:
        p.start()
    result = queue.get(timeout=600)
    for p in procs:
        p.join(timeout=60)
    for name, r in result.items():
        print(f"all-reduce {name}: {r['mib']:.1f} MiB in {r['median_ms']:.1f} ms ({'nccl' if cuda else 'gloo'}, "
              f"{nproc} processes)", flush=True)
    return result


# ---------------------------------------------------------------- touched rows
def touched_rows(args) -> dict:
    from ppo_nerf.configs import preset
    from ppo_nerf.data.dataset import load_dataset
    from ppo_nerf.data.images import composite
    from ppo_nerf.engine.pixels import PixelSampler
    from ppo_nerf.pipeline import build_model, fit_to_scene, load_run
    from ppo_nerf.sizes import training_sizes

    data = load_dataset(args.data, "train", args.downscale)
    models = {}
    cfg = training_sizes(preset(args.preset), torch.device("cpu"))  # "auto" sizes as a CPU run has them
    cfg.data, cfg.downscale = str(args.data), args.downscale
    cfg, box = fit_to_scene(cfg, data)
    torch.manual_seed(0)
    models["fresh"] = (build_model(cfg, box), cfg)
    if args.run:
        run_cfg, model = load_run(Path(args.run), torch.device("cpu"))[:2]
        models["trained"] = (model, run_cfg)
    out = {}
    for name, (model, c) in models.items():
        model.train()
        pixels = PixelSampler(data, torch.device("cpu"))
        # As many rays as the batch-size controller would draw for this field: the preset's samples per step.
        with torch.no_grad():
            probe, _ = pixels(4096, model.space)
            spr = max(float(model.training_forward(probe, torch.ones(4096, 3), 0.0)["samples_per_ray"].float().mean()), 1.0)
        n_rays = int(min(max(c.train.target_samples_per_step / spr, c.train.min_rays), c.train.max_rays))
        torch.manual_seed(1)
        rays, rgba = pixels(n_rays, model.space)
        bg = torch.rand(n_rays, 3)
        out_ = model.training_forward(rays, bg, 0.0)
        loss = model.training_loss(out_, composite(rgba, bg))
        model.zero_grad(set_to_none=True)
        loss.backward()
        table = model.field.grid_parameters()[0]
        rows = (table.grad.abs().sum(1) > 0)
        out[name] = {"rays": n_rays, "samples": int(out_["samples_per_ray"].sum()), "rows": int(table.shape[0]),
                     "touched_rows": int(rows.sum()), "touched_share": float(rows.float().mean())}
        print(f"touched rows ({name} field, {n_rays} rays, {out[name]['samples']} samples): "
              f"{out[name]['touched_share']:.1%} of {table.shape[0]}", flush=True)
    return out


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="ngp-occ")
    ap.add_argument("--downscale", type=int, default=4)
    ap.add_argument("--steps", type=int, default=60)
    ap.add_argument("--rounds", type=int, default=3)
    ap.add_argument("--nproc", type=int, default=2)
    ap.add_argument("--device", default="cpu", help="the train commands' --device; cuda: NCCL all-reduce, one GPU per "
                    "process (a GPU machine's protocol)")
    ap.add_argument("--run", default=None, help="a trained run of the preset, for the touched rows of a trained field")
    ap.add_argument("--skip", default="", help="comma-separated: throughput, allreduce, touched")
    ap.add_argument("--output", required=True)
    args = ap.parse_args()
    skip = set(filter(None, args.skip.split(",")))
    report = {"command": " ".join([Path(sys.argv[0]).as_posix()] + sys.argv[1:]), "preset": args.preset,
              "device": args.device, "gpus": [torch.cuda.get_device_name(i) for i in range(torch.cuda.device_count())],
              "downscale": args.downscale, "steps": args.steps, "nproc": args.nproc,
              "machine": {"platform": platform.platform(), "cpus": os.cpu_count()}, "torch": torch.__version__}
    if "allreduce" not in skip:
        report["allreduce"] = allreduce(args.nproc, cuda=args.device.startswith("cuda"))
        report["allreduce_backend"] = "nccl" if args.device.startswith("cuda") else "gloo"
    if "touched" not in skip:
        report["touched_rows"] = touched_rows(args)
    if "throughput" not in skip:
        report["throughput"] = throughput(args)
        t = report["throughput"]
        print(f"\n{args.nproc} processes / 1: {t['ratio']:.2f}x the global training rays per second")
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(report, indent=1))
    print(f"wrote {args.output}")


if __name__ == "__main__":
    main()
