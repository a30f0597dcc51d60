"""Training-step throughput of an Instant-NGP field: every grid backend x MLP backend x precision.

One training step = hash encode 2^16 random points + density MLP (32 -> 64 -> 16, ReLU; the
first output is density) + colour MLP (16 SH + 16 geo -> 64 -> 64 -> 3, sigmoid) + MSE
backward + Adam step (lr 1e-2, betas (0.9, 0.99), grid eps 1e-15, as the trainer builds it).
Median of ``--steps`` steps after ``--warmup`` steps, for each grid backend (cpp, torch), MLP
backend (torch = nn.Sequential under autocast, fused = fields/fused_mlp.py's oneDNN node, cpp = its
tiled C++ kernel, fp32 on the CPU only) and precision (fp32,
and bf16 where the CPU has bf16 units or ``--bf16 always``), the previous default (cpp grid,
torch MLPs in fp32, foreach and fused Adam) and the plain eager reference (per level, per corner
``table[idx]`` with autograd), in one run, interleaved round-robin so that load from other
processes hits all configurations alike. Also times
the optimizer alone (foreach / fused / lazy row-sparse Adam) and a bare ``index_add_`` of
N * L * 8 random rows, the memory-bound floor of the backward scatter.

    python benchmarks/field_throughput.py                     # paper defaults, 2^16 points
    python benchmarks/field_throughput.py --log2-table 15     # a smaller table
The last line is ``train-step throughput: X M points/s (Y x the eager reference)``.
"""

from __future__ import annotations

import argparse
import functools
import os
import statistics
import sys
import time
from pathlib import Path

# Stock torch by default. Large tensors (the reference's 128 table-sized gradients) are
# re-allocated every step and page faults cost it dearly; THP_MEM_ALLOC_ENABLE=1 (read by torch
# once, at import) makes torch use transparent huge pages and roughly halves the reference's
# time while barely changing the fast path: docs/hash_grid.md reports both.

import torch  # noqa: E402

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))  # run from a checkout without install

from ppo_nerf.encodings import hash_grid_fast  # noqa: E402
from ppo_nerf.encodings.hash_grid import HashGridConfig, HashGridEncoding  # noqa: E402
from ppo_nerf.encodings.spherical_harmonics import sh_encode  # noqa: E402
from ppo_nerf.adam import adam  # noqa: E402
from ppo_nerf.fields import fused_mlp as fused_mlp_module  # noqa: E402
from ppo_nerf.fields.fused_mlp import fused_mlp, reference_mlp  # noqa: E402
from ppo_nerf.fields.precision import cpu_bf16_flags, cpu_has_bf16_units  # noqa: E402


class TinyField(torch.nn.Module):
    """Hash grid + density MLP + colour MLP, the shape of the NGP field."""

    def __init__(self, cfg: HashGridConfig, mlp: str = "torch", dtype: torch.dtype = torch.float32):
        super().__init__()
        kernels = {"fused": functools.partial(fused_mlp, kernel="onednn"), "cpp": functools.partial(fused_mlp, kernel="cpp")}
        self.mlp = kernels.get(mlp, reference_mlp)
        self.dtype = dtype
        self.grid = HashGridEncoding(cfg)
        self.density_mlp = torch.nn.Sequential(
            torch.nn.Linear(self.grid.out_dim, 64), torch.nn.ReLU(), torch.nn.Linear(64, 16)
        )
        self.colour_mlp = torch.nn.Sequential(
            torch.nn.Linear(16 + 16, 64), torch.nn.ReLU(),
            torch.nn.Linear(64, 64), torch.nn.ReLU(),
            torch.nn.Linear(64, 3),
        )

    def forward(self, x: torch.Tensor, d: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        # as fields/ngp.py: the MLPs in the compute dtype, density and colour back in fp32
        h = self.mlp(self.density_mlp, self.grid(x), self.dtype)  # (N, 16)
        density = torch.exp(h[:, 0].float())  # trunc_exp in the real field
        rgb = torch.sigmoid(self.mlp(self.colour_mlp, torch.cat([sh_encode(d, 4).to(h.dtype), h], dim=-1),
                                     self.dtype).float())  # (N, 3)
        return density, rgb


def param_groups(field: TinyField) -> list[dict]:
    mlp = list(field.density_mlp.parameters()) + list(field.colour_mlp.parameters())
    return [{"params": list(field.grid.parameters()), "eps": 1e-15}, {"params": mlp}]


def sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


class Trainee:
    """One field + optimizer to time; ``step()`` runs and times one training step."""

    def __init__(self, name, cfg, optim_kind, data, device, seed=0, mlp="torch", precision="fp32"):
        torch.manual_seed(seed)
        self.name, self.optim_kind, self.data, self.device = name, optim_kind, data, device
        self.mlp, self.precision = mlp, precision
        dtype = torch.bfloat16 if precision == "bf16" else torch.float32
        self.field = TinyField(cfg, mlp, dtype).to(device)
        groups = param_groups(self.field)
        if optim_kind == "fused":
            self.opt = adam(groups, lr=1e-2, betas=(0.9, 0.99))
        else:  # the trainer's plain construction (foreach step by default)
            self.opt = torch.optim.Adam(groups, lr=1e-2, betas=(0.9, 0.99))
        self.backend = self.field.grid.backend_for(device)
        self.times: list[float] = []

    def step(self, record: bool) -> None:
        x, d, target = self.data
        sync(self.device)
        t0 = time.perf_counter()
        self.opt.zero_grad(set_to_none=True)
        density, rgb = self.field(x, d)
        loss = torch.nn.functional.mse_loss(rgb, target) + 1e-4 * density.mean()
        loss.backward()
        self.opt.step()
        sync(self.device)
        if record:
            self.times.append(time.perf_counter() - t0)

    @property
    def median(self) -> float:
        return statistics.median(self.times)


def run_interleaved(fast: list[Trainee], ref: Trainee | None, steps: int, ref_steps: int, warmup: int) -> None:
    """Round-robin over all trainees, one step each per round, so that load from other
    processes on a shared machine hits every configuration alike."""
    for r in range(warmup + max(steps, ref_steps)):
        for t in fast:
            if r < warmup + steps:
                t.step(record=r >= warmup)
        if ref is not None and r < 1 + ref_steps:  # the slow reference: 1 warm-up step
            ref.step(record=r >= 1)


def lazy_adam_step(p, grad, m, v, step, lr=1e-2, b1=0.9, b2=0.99, eps=1e-15):
    """Row-sparse ("lazy") Adam: update only rows whose gradient is non-zero."""
    rows = grad.abs().sum(1).nonzero().squeeze(1)
    g = grad.index_select(0, rows)
    mr = m.index_select(0, rows).mul_(b1).add_(g, alpha=1 - b1)
    vr = v.index_select(0, rows).mul_(b2).addcmul_(g, g, value=1 - b2)
    m.index_copy_(0, rows, mr)
    v.index_copy_(0, rows, vr)
    c1, c2 = 1 - b1**step, 1 - b2**step
    upd = (mr / c1) / ((vr / c2).sqrt_().add_(eps))
    p.index_add_(0, rows, upd, alpha=-lr)
    return rows.numel()


def micro_benchmarks(cfg, n_points, device, reps=5):
    """Optimizer-only steps and a bare scatter; returns printable lines."""
    lines = []
    grid = HashGridEncoding(HashGridConfig(**{**cfg.__dict__, "backend": "torch"})).to(device)
    n_rows, F = grid.params.shape
    L = grid.layout.n_levels
    x = torch.rand(n_points, 3, device=device)
    out = grid(x)
    out.backward(torch.randn_like(out))
    grad = grid.params.grad.detach().clone()
    touched = int((grad.abs().sum(1) != 0).sum())
    lines.append(f"  table rows {n_rows} x F={F} ({n_rows * F / 1e6:.1f} M floats); rows touched per step {touched} ({100 * touched / n_rows:.0f}%)")

    def med(fn):
        ts = []
        for _ in range(reps + 1):
            sync(device)
            t0 = time.perf_counter()
            fn()
            sync(device)
            ts.append(time.perf_counter() - t0)
        return statistics.median(ts[1:]) * 1e3

    for kind in ("foreach", "fused"):
        p = torch.nn.Parameter(grid.params.detach().clone())
        opt = torch.optim.Adam([p], lr=1e-2, betas=(0.9, 0.99), eps=1e-15, **{kind: True})

        def step():
            p.grad = grad
            opt.step()

        lines.append(f"  Adam({kind}=True) step on the table: {med(step):.1f} ms")
    p = grid.params.detach().clone()
    m, v = torch.zeros_like(p), torch.zeros_like(p)
    counter = [0]

    def lazy():
        counter[0] += 1
        lazy_adam_step(p, grad, m, v, counter[0])

    lines.append(f"  lazy row-sparse Adam step on the table: {med(lazy):.1f} ms")
    n_updates = n_points * L * 8
    idx = torch.randint(0, n_rows, (n_updates,), device=device)
    src = torch.randn(n_updates, F, device=device)

    def scatter():
        torch.zeros(n_rows, F, device=device).index_add_(0, idx, src)

    lines.append(f"  bare index_add_ of {n_updates / 1e6:.1f} M random rows into a zero table: {med(scatter):.1f} ms")
    flat_idx = (idx[:, None] * F + torch.arange(F, device=device)).reshape(-1)
    flat_src = src.reshape(-1)

    def gather():
        grid.params.detach().reshape(-1).index_select(0, flat_idx)

    lines.append(f"  bare gather of the same {n_updates / 1e6:.1f} M rows: {med(gather):.1f} ms")

    def flat_scatter():
        torch.zeros(n_rows * F, device=device).scatter_add_(0, flat_idx, flat_src)

    lines.append(f"  bare 1-D scatter_add_ of the same rows: {med(flat_scatter):.1f} ms")
    ext = hash_grid_fast.load_extension() if device.type == "cpu" else None
    if ext is not None:
        lt = grid._lt(device)
        table = grid.params.detach()
        g_out = torch.randn(n_points, L * F)
        fwd = med(lambda: ext.forward(x, table, lt.meta))
        bwd = med(lambda: ext.backward(x, g_out, lt.meta, n_rows, F))
        lines.append(f"  C++ encode kernel alone: forward {fwd:.1f} ms, backward (zero + scatter) {bwd:.1f} ms")
    return lines


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--points", type=int, default=1 << 16, help="points per training step")
    ap.add_argument("--log2-table", type=int, default=19, help="log2 of the hash table size T")
    ap.add_argument("--levels", type=int, default=16, help="L, number of levels")
    ap.add_argument("--steps", type=int, default=10, help="timed steps (fast paths)")
    ap.add_argument("--ref-steps", type=int, default=3, help="timed steps of the slow eager reference")
    ap.add_argument("--warmup", type=int, default=2, help="untimed steps first")
    ap.add_argument("--backend", default="all", choices=["all", "auto", "cpp", "torch"], help="fast backend(s) to time")
    ap.add_argument("--threads", type=int, default=0, help="torch CPU threads (0: torch's default)")
    ap.add_argument("--device", default="auto", choices=["auto", "cpu", "cuda"])
    ap.add_argument("--no-reference", action="store_true", help="skip the eager reference (ratio not printed)")
    ap.add_argument("--no-micro", action="store_true", help="skip optimizer/scatter micro-benchmarks")
    ap.add_argument("--bf16", default="auto", choices=["auto", "always"],
                    help="time bf16 where the CPU has bf16 units (auto) or everywhere (always: emulated bf16 too)")
    args = ap.parse_args(argv)

    if args.threads > 0:
        torch.set_num_threads(args.threads)
    if args.device == "auto":
        device = torch.device("cuda" if torch.cuda.is_available() else "cpu")
    else:
        device = torch.device(args.device)
    base = HashGridConfig(n_levels=args.levels, n_features_per_level=2, log2_hashmap_size=args.log2_table,
                          base_resolution=16, max_resolution=2048)
    if device.type == "cpu":
        t0 = time.perf_counter()
        ext = hash_grid_fast.load_extension()
        ext_note = f"built/loaded in {time.perf_counter() - t0:.1f} s" if ext else f"unavailable: {hash_grid_fast.extension_error()}"
    else:
        ext_note = "CPU only, not used on CUDA"
    print(f"device {device}, torch {torch.__version__}, threads {torch.get_num_threads()}, "
          f"THP_MEM_ALLOC_ENABLE={os.environ.get('THP_MEM_ALLOC_ENABLE')}")
    print(f"hash grid L={base.n_levels} F={base.n_features_per_level} T=2^{base.log2_hashmap_size} "
          f"N_min={base.base_resolution} N_max={base.max_resolution}; {args.points} points/step; "
          f"median of {args.steps} steps (reference {args.ref_steps}) after {args.warmup} warm-up")
    print(f"C++ extension: {ext_note}")

    torch.manual_seed(0)
    x = torch.rand(args.points, 3, device=device)
    d = torch.nn.functional.normalize(torch.randn(args.points, 3, device=device), dim=-1)
    target = torch.rand(args.points, 3, device=device)
    data = (x, d, target)

    if args.backend == "all":
        backends = ["cpp", "torch"] if device.type == "cpu" and hash_grid_fast.load_extension() else ["torch"]
    else:
        backends = [args.backend]
    cpp_mlp = device.type == "cpu" and fused_mlp_module.EXTENSION.load() is not None
    print(f"C++ MLP kernel: {'built/loaded' if cpp_mlp else 'unavailable: ' + str(fused_mlp_module.EXTENSION.error)}")
    precisions = ["fp32", "bf16"] if args.bf16 == "always" or (device.type == "cpu" and cpu_has_bf16_units()) else ["fp32"]
    print(f"CPU bf16 units: {', '.join(cpu_bf16_flags()) or 'none'}; precisions timed: {', '.join(precisions)}")
    fast = [Trainee("previous default", HashGridConfig(**{**base.__dict__, "backend": backends[0]}), kind, data, device)
            for kind in ("foreach", "fused")]  # grid backend, torch MLPs in fp32: the old step, as the baseline
    fast += [
        Trainee("", HashGridConfig(**{**base.__dict__, "backend": backend}), "fused", data, device, mlp=mlp,
                precision=prec)
        for backend in backends for mlp in ("torch", "fused", "cpp") for prec in precisions
        if (backend, mlp, prec) != (backends[0], "torch", "fp32")  # that one is the baseline above
        and (mlp != "cpp" or (prec == "fp32" and cpp_mlp))  # the C++ MLP kernel is fp32 on the CPU only
    ]
    ref = None
    if not args.no_reference:
        ref = Trainee("eager reference", HashGridConfig(**{**base.__dict__, "backend": "reference"}), "foreach", data, device)
    run_interleaved(fast, ref, args.steps, args.ref_steps, args.warmup)
    report(args, device, fast, ref)


def report(args, device, fast: list[Trainee], ref: Trainee | None) -> None:
    """One line per configuration, the micro-benchmarks, then the ratios to the baseline and the reference."""
    base_sec = fast[1].median  # the previous default with fused Adam
    for t in fast:
        print(f"  {t.name or 'fast':<16} grid={t.backend:<6} mlp={t.mlp:<6} {t.precision:<5} Adam {t.optim_kind:<8}:"
              f" {t.median * 1e3:8.1f} ms/step  {args.points / t.median / 1e6:6.3f} M points/s"
              f"  {base_sec / t.median:5.2f} x the previous default")
    ref_sec = None
    if ref is not None:
        ref_sec = ref.median
        print(f"  eager reference    Adam foreach : {ref_sec * 1e3:8.1f} ms/step  {args.points / ref_sec / 1e6:6.3f} M points/s")
    if not args.no_micro:
        print("micro-benchmarks:")
        for line in micro_benchmarks(HashGridConfig(n_levels=args.levels, log2_hashmap_size=args.log2_table),
                                     args.points, device):
            print(line)
    for label, pool in (("fp32", [t for t in fast if t.precision == "fp32"]), ("any precision", fast)):
        best = min(pool, key=lambda t: t.median)
        ratio = f", {ref_sec / best.median:.1f} x the eager reference" if ref_sec else ""
        print(f"fastest in {label}: grid={best.backend}, mlp={best.mlp}, {best.precision}, Adam {best.optim_kind}: "
              f"{base_sec / best.median:.2f} x the previous default{ratio}")
    best = min(fast, key=lambda t: t.median)
    ratio = f" ({ref_sec / best.median:.1f} x the eager reference)" if ref_sec else ""
    print(f"train-step throughput: {args.points / best.median / 1e6:.2f} M points/s{ratio}")

if __name__ == "__main__":
    main()
