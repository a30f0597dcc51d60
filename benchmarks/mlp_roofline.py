"""How close the field's two tiny MLPs run to this CPU's matmul peak, and what that bounds.

The field train step (``benchmarks/field_throughput.py``) spends most of its time in the density MLP
(32 -> 64 -> 16) and the colour MLP (32 -> 64 -> 64 -> 3). Any kernel for them, fused or not,
must still do their multiply-adds: 2 * N * sum(K * M) flops forward and twice that backward
(the input gradient and the weight gradient of every layer). This script measures, in one run:

- the CPU's fp32 matmul peak: a large square ``mm`` (2048^3, all threads), GFLOP/s, timed in the
  same rounds as the MLPs;
- each MLP's forward and forward + backward on N points, through the fused node with oneDNN's
  linear per layer ("fused"), through the tiled C++ kernel ("cpp", ``fields/csrc/mlp.cpp``, the
  trainer's fp32 default on the CPU) and through ``nn.Sequential`` autograd, in ms and GFLOP/s;
- the bound: the time both MLPs would take at the measured peak, and so the largest speed-up
  of the field train step that a perfect MLP kernel could buy (Amdahl), given that step's time
  (``--step-ms``, measured by field_throughput.py in the same sitting; without it the script
  times one itself, as field_throughput.py does, with the trainer's MLP path: the C++ kernel where
  it builds, else the oneDNN node).

    python benchmarks/mlp_roofline.py --out docs/results/mlp_roofline_amd_avx2.json

Median of ``--reps`` after a warm-up; interleaved so that load from other processes hits all
alike. The ratio printed last is an upper bound: no kernel runs every layer at the peak.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))  # run from a checkout without install

from ppo_nerf.fields.fused_mlp import EXTENSION, fused_mlp  # noqa: E402
from ppo_nerf.fields.precision import cpu_bf16_flags  # noqa: E402
from ppo_nerf.mlp import mlp  # noqa: E402

# (name, in, hidden, hidden layers, out): the NGP field's MLPs, as fields/ngp.py builds them
MLPS = {"density": (32, 64, 1, 16), "colour": (32, 64, 2, 3)}


def widths(shape: tuple[int, int, int, int]) -> list[int]:
    d_in, hidden, n_hidden, d_out = shape
    return [d_in] + [hidden] * n_hidden + [d_out]


def forward_flops(widths: list[int], n: int) -> int:
    """2 N sum(K M): one multiply-add per weight per point."""
    return 2 * n * sum(k * m for k, m in zip(widths[:-1], widths[1:]))


def timed(fn, reps: int) -> float:
    """Median ms of fn() over reps calls, after two warm-up calls."""
    return interleaved([fn], reps)[0]


def interleaved(fns, reps: int) -> list[float]:
    """Median ms of each fn over reps rounds, one call of each per round (after two warm-up
    rounds), so that the VM's drifting speed hits every case alike."""
    times: list[list[float]] = [[] for _ in fns]
    for r in range(reps + 2):
        for fn, out in zip(fns, times):
            t0 = time.perf_counter()
            fn()
            if r >= 2:
                out.append((time.perf_counter() - t0) * 1e3)
    return [statistics.median(t) for t in times]


def mlp_cases(n: int):
    """For each MLP and path: a forward-only and a forward+backward closure."""
    torch.manual_seed(0)
    for name, shape in MLPS.items():
        net, ws = mlp(*shape), widths(shape)
        x = torch.randn(n, ws[0], requires_grad=True)
        g = torch.randn(n, ws[-1])
        paths = [("fused", lambda net, x: fused_mlp(net, x, kernel="onednn")), ("nn.Sequential", lambda net, x: net(x))]
        if EXTENSION.load() is not None:
            paths.insert(1, ("cpp", lambda net, x: fused_mlp(net, x, kernel="cpp")))
        for path, run in paths:
            def fwd(net=net, x=x, run=run):
                with torch.no_grad():
                    run(net, x)

            def fwd_bwd(net=net, x=x, g=g, run=run):
                net.zero_grad(set_to_none=True)
                x.grad = None
                run(net, x).backward(g)

            yield name, ws, path, fwd, fwd_bwd


def field_step_ms(n: int, reps: int, mlp: str) -> float:
    """The field train step of field_throughput.py (cpp grid, the MLPs by ``mlp``, fused Adam, fp32)."""
    import field_throughput as ft  # noqa: PLC0415  (the benchmark beside this one)
    from ppo_nerf.encodings.hash_grid import HashGridConfig  # noqa: PLC0415

    data = (torch.rand(n, 3), torch.nn.functional.normalize(torch.randn(n, 3), dim=-1), torch.rand(n, 3))
    t = ft.Trainee("cpp+" + mlp, HashGridConfig(backend="cpp"), "fused", data, torch.device("cpu"), mlp=mlp)
    return timed(lambda: t.step(record=False), reps)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1 << 16, help="N, points per step (field_throughput's default)")
    ap.add_argument("--peak-size", type=int, default=2048, help="side of the square matmul that measures the peak")
    ap.add_argument("--reps", type=int, default=10, help="timed calls per case (median)")
    ap.add_argument("--step-ms", type=float, default=None,
                    help="the field train step's ms from field_throughput.py; timed here when left out")
    ap.add_argument("--out", type=Path, default=None, help="write the numbers as JSON here")
    args = ap.parse_args(argv)
    n = args.points

    cases = list(mlp_cases(n))
    fns = [f for _, _, _, fwd, fwd_bwd in cases for f in (fwd, fwd_bwd)]
    a, b = torch.randn(args.peak_size, args.peak_size), torch.randn(args.peak_size, args.peak_size)
    fns.append(lambda: torch.mm(a, b))
    ms = interleaved(fns, args.reps)
    peak = 2 * args.peak_size**3 / (ms[-1] * 1e-3) / 1e9
    rows = []
    for i, (name, ws, path, _, _) in enumerate(cases):
        flops = forward_flops(ws, n)
        f_ms, fb_ms = ms[2 * i], ms[2 * i + 1]
        rows.append({"mlp": name, "widths": ws, "path": path, "forward_ms": f_ms, "forward_backward_ms": fb_ms,
                     "forward_gflops": flops / (f_ms * 1e-3) / 1e9,
                     "forward_backward_gflops": 3 * flops / (fb_ms * 1e-3) / 1e9})

    total_flops = 3 * sum(forward_flops(widths(shape), n) for shape in MLPS.values())
    floor_ms = total_flops / (peak * 1e9) * 1e3
    # the trainer's own path on this machine: the C++ kernel where it builds, else the oneDNN node
    default = "cpp" if any(r["path"] == "cpp" for r in rows) else "fused"
    path_ms = {p: sum(r["forward_backward_ms"] for r in rows if r["path"] == p) for p in {r["path"] for r in rows}}
    step_ms = args.step_ms if args.step_ms is not None else field_step_ms(n, args.reps, default)
    best_step_ms = step_ms - path_ms[default] + floor_ms

    print(f"CPU: {platform.processor() or platform.machine()}, {torch.get_num_threads()} threads, "
          f"bf16 flags: {', '.join(cpu_bf16_flags()) or 'none'}")
    print(f"fp32 matmul peak ({args.peak_size}^3): {peak:.1f} GFLOP/s")
    print(f"{'mlp':8} {'path':14} {'fwd ms':>8} {'fwd GF/s':>9} {'fwd+bwd ms':>11} {'GF/s':>7} {'of peak':>8}")
    for r in rows:
        print(f"{r['mlp']:8} {r['path']:14} {r['forward_ms']:8.2f} {r['forward_gflops']:9.1f} "
              f"{r['forward_backward_ms']:11.2f} {r['forward_backward_gflops']:7.1f} "
              f"{r['forward_backward_gflops'] / peak:8.0%}")
    print(f"both MLPs, forward + backward: {total_flops / 1e9:.2f} GFLOP; "
          + "; ".join(f"{p} {ms:.1f} ms" for p, ms in sorted(path_ms.items())) + f"; at the peak {floor_ms:.1f} ms")
    print(f"field train step ({default} MLPs) {step_ms:.1f} ms; with the MLPs at the peak {best_step_ms:.1f} ms: "
          f"at most {step_ms / best_step_ms:.2f}x from any MLP kernel")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({
            "command": "python benchmarks/mlp_roofline.py " + " ".join(argv if argv is not None else sys.argv[1:]),
            "cpu_bf16_flags": cpu_bf16_flags(), "threads": torch.get_num_threads(), "torch": torch.__version__,
            "points": n, "peak_gflops": peak, "rows": rows, "mlp_gflop_forward_backward": total_flops / 1e9,
            "mlps_ms_by_path": path_ms, "field_step_mlp_path": default, "mlps_at_peak_ms": floor_ms,
            "field_step_ms": step_ms,
            "field_step_ms_timed_here": args.step_ms is None,
            "field_step_at_peak_ms": best_step_ms, "largest_step_speedup": step_ms / best_step_ms,
        }, indent=2) + "\n")


if __name__ == "__main__":
    main()
