"""The hash grid's C++ kernels, level by level, against an earlier version of their source; and the
step's other table-sized read, the gradient guard.

Builds this checkout's ``encodings/csrc/hash_grid.cpp`` (as the trainer does) and, with
``--baseline REV``, the same file at git revision REV under a name of its own, then times in one
process, interleaved round by round so that load from other processes hits both alike:

- the forward (encode) and the backward (zero + scatter-add into the table gradient) over all
  levels, on ``--points`` points, all threads;
- each level alone (one thread, a one-level layout): a dense level that fits in cache against a
  hashed one says whether the kernel is bound by its instructions or by its memory;

on two kinds of points: ``rays`` (points along 512 rays, in order: what a sampler gives) and
``random`` (uniform in the unit cube: field_throughput.py's). Then the two ways to find the
largest gradient magnitude over the table's gradient and the MLPs' (the trainer's non-finite
guard): ``_foreach_norm(grads, inf)`` and one ``aminmax`` per tensor.

    python benchmarks/hash_grid_kernels.py --baseline 47a08ec --out docs/results/hash_grid_kernels_1224.json

Minimum of 5 calls per round, median over ``--rounds`` rounds.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT / "src"))  # run from a checkout without install

from ppo_nerf import native  # noqa: E402
from ppo_nerf.encodings import hash_grid_fast  # noqa: E402
from ppo_nerf.encodings.hash_grid import HashGridConfig, HashGridEncoding  # noqa: E402
from ppo_nerf.fields.precision import cpu_bf16_flags  # noqa: E402

SOURCE = "src/ppo_nerf/encodings/csrc/hash_grid.cpp"


def baseline_extension(rev: str, folder: str):
    """The kernels as they were at ``rev``, built with that revision's flags (-march=native from 119ab11 on)."""
    text = subprocess.run(["git", "show", f"{rev}:{SOURCE}"], cwd=ROOT, check=True, capture_output=True, text=True).stdout
    path = os.path.join(folder, f"hash_grid_{rev}.cpp")
    with open(path, "w") as f:
        f.write(text)
    flags = ("-march=native",) if "kLanes" in text else ()
    ext = native.Extension(f"hash_grid_{rev}", path, flags)
    if ext.load() is None:
        raise SystemExit(f"{path}: the baseline did not build: {ext.error}")
    return ext.module


def cpu_model() -> str:
    """This CPU's model name (Linux), or the platform's processor string."""
    lines = [ln.split(":", 1)[1].strip() for ln in native.cpu_signature().splitlines() if ln.startswith("model name")]
    return lines[0] if lines else (platform.processor() or platform.machine())


def best_of(fn, calls: int = 5) -> float:
    """The fastest of ``calls`` calls after one untimed call, in ms."""
    fn()
    times = []
    for _ in range(calls):
        t0 = time.perf_counter()
        fn()
        times.append(time.perf_counter() - t0)
    return 1e3 * min(times)


def ray_points(n: int, gen: torch.Generator) -> torch.Tensor:
    """n points along 512 rays through the unit cube's middle, in ray order (n, 3)."""
    per_ray = max(1, n // 512)
    o = torch.rand(512, 1, 3, generator=gen) * 0.2 + 0.4
    d = torch.nn.functional.normalize(torch.randn(512, 1, 3, generator=gen), dim=-1)
    t = torch.linspace(0, 0.5, per_ray)[None, :, None]
    return (o + d * t).reshape(-1, 3).clamp(0, 1)[:n].contiguous()


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--baseline", help="git revision whose hash_grid.cpp is timed beside this checkout's")
    ap.add_argument("--points", type=int, default=1 << 16)
    ap.add_argument("--rounds", type=int, default=6)
    ap.add_argument("--levels-alone", default="0,4,5,10,15", help="levels timed one at a time (one thread)")
    ap.add_argument("--out", type=Path)
    args = ap.parse_args()

    current = hash_grid_fast.load_extension()
    if current is None:
        raise SystemExit(f"{SOURCE}: the C++ extension did not build: {hash_grid_fast.extension_error()}")
    with tempfile.TemporaryDirectory() as folder:
        builds = {"current": current}
        if args.baseline:
            builds[args.baseline] = baseline_extension(args.baseline, folder)
        gen = torch.Generator().manual_seed(0)
        torch.manual_seed(0)
        enc = HashGridEncoding(HashGridConfig())
        lt = enc._lt(torch.device("cpu"))
        table = enc.params.data.normal_(generator=gen)
        n, rows, F = args.points, enc.layout.n_rows, enc.layout.n_features
        points = {"rays": ray_points(n, gen), "random": torch.rand(n, 3, generator=gen)}
        grad_out = torch.randn(n, enc.out_dim, generator=gen)
        alone = [int(v) for v in args.levels_alone.split(",")]
        threads = torch.get_num_threads()

        # the builds agree before they are timed
        for name, x in points.items():
            outs = [m.forward(x, table, lt.meta) for m in builds.values()]
            grads = [m.backward(x, grad_out, lt.meta, rows, F) for m in builds.values()]
            for o, g in zip(outs[1:], grads[1:]):
                torch.testing.assert_close(o, outs[0], rtol=1e-5, atol=1e-5)
                torch.testing.assert_close(g, grads[0], rtol=1e-4, atol=1e-4)

        times: dict[str, list[float]] = {}
        for _ in range(args.rounds):
            for pname, x in points.items():
                for bname, m in builds.items():
                    torch.set_num_threads(threads)
                    times.setdefault(f"{pname} all levels forward {bname}", []).append(
                        best_of(lambda: m.forward(x, table, lt.meta)))
                    times.setdefault(f"{pname} all levels backward {bname}", []).append(
                        best_of(lambda: m.backward(x, grad_out, lt.meta, rows, F)))
                    torch.set_num_threads(1)
                    for level in alone:
                        meta = lt.meta[level:level + 1].clone()
                        times.setdefault(f"{pname} level {level} alone forward {bname}", []).append(
                            best_of(lambda: m.forward(x, table, meta)))
                        meta[0, 1] = 0  # the backward's one-level table starts at row 0
                        size = int(meta[0, 2])
                        times.setdefault(f"{pname} level {level} alone backward {bname}", []).append(
                            best_of(lambda: m.backward(x, grad_out[:, level * F:(level + 1) * F].contiguous(),
                                                       meta, size, F)))
                    torch.set_num_threads(threads)

        # the non-finite guard's read of every gradient: the table's and the MLPs'
        grads = [torch.randn(rows, F, generator=gen)] + [torch.randn(s, generator=gen) for s in
                                                         [(64, 32), (64,), (16, 64), (16,), (64, 31), (64,), (64, 64),
                                                          (64,), (3, 64), (3,)]]
        guard = {"inf-norm (_foreach_norm)": lambda: torch.stack(
                     [v.float() for v in torch._foreach_norm(grads, math.inf)]).max(),
                 "aminmax per tensor": lambda: torch.stack(
                     [e.float() for g in grads for e in torch.aminmax(g)]).abs().max()}
        for _ in range(args.rounds):
            for name, fn in guard.items():
                times.setdefault(f"gradient guard {name}", []).append(best_of(fn))

    medians = {k: statistics.median(v) for k, v in times.items()}
    print(f"hash grid L={enc.layout.n_levels} F={F} T=2^19, {n} points, {threads} threads, "
          f"builds: {', '.join(builds)}; ms, median of {args.rounds} rounds (best of 5 calls each)")
    for key, value in medians.items():
        print(f"  {key:52s} {value:8.2f} ms")
    if args.baseline:
        for pname in points:
            for part in ("forward", "backward"):
                a = medians[f"{pname} all levels {part} current"]
                b = medians[f"{pname} all levels {part} {args.baseline}"]
                print(f"{pname} {part}: {a:.2f} ms against {b:.2f} ({b / a:.2f}x)")
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps({
            "what": "hash grid C++ kernels (all levels, all threads; one level alone, one thread) and the gradient guard",
            "how": "python benchmarks/hash_grid_kernels.py" + (f" --baseline {args.baseline}" if args.baseline else "")
                   + f" --points {n} --rounds {args.rounds}",
            "cpu": cpu_model(), "threads": threads,
            "bf16_flags": cpu_bf16_flags(), "torch": torch.__version__,
            "THP_MEM_ALLOC_ENABLE": os.environ.get("THP_MEM_ALLOC_ENABLE"),
            "median_ms": medians, "rounds_ms": times}, indent=2) + "\n")


if __name__ == "__main__":
    main()
