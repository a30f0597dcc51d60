"""Train and evaluate presets side by side under one time budget, one after another, each in its
own process (so peak memory is that preset's alone), and print a markdown table.

    python benchmarks/presets_lego.py --data ../shared/data/lego --downscale 4 --max-time 300 \
        --presets ngp-uniform,ngp-occ,nerf,ppo-nerf --output outputs/bench-lego

The table (and results.json beside it) is what docs/benchmarks.md quotes. `--eval-views K`
evaluates only the first K test views (the original NeRF needs tens of seconds per image on a CPU).
"""

from __future__ import annotations

import argparse
import json
import platform
import subprocess
import sys
import time
from pathlib import Path


def run(cmd: list[str]) -> None:
    print("+", " ".join(cmd), flush=True)
    subprocess.run(cmd, check=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--data", required=True)
    p.add_argument("--presets", default="ngp-uniform,ngp-occ,nerf,ppo-nerf")
    p.add_argument("--downscale", type=int, default=4)
    p.add_argument("--max-time", type=float, default=300.0)
    p.add_argument("--eval-views", type=int, default=None)
    p.add_argument("--device", default="cpu")
    p.add_argument("--output", default="outputs/bench-lego")
    args = p.parse_args()
    out = Path(args.output)
    out.mkdir(parents=True, exist_ok=True)
    exe = [sys.executable, "-m", "ppo_nerf"]
    rows = []
    for name in args.presets.split(","):
        run_dir = out / name
        t = time.perf_counter()
        run(exe + ["train", "--data", args.data, "--preset", name, "--downscale", str(args.downscale),
                   "--max-time", str(args.max_time), "--device", args.device, "--output", str(run_dir), "--overwrite"])
        wall = time.perf_counter() - t
        cmd = exe + ["eval", "--run", str(run_dir), "--device", args.device, "--output", str(run_dir / "eval" / "test.json")]
        if args.eval_views:
            cmd += ["--max-views", str(args.eval_views)]
        run(cmd)
        report = json.loads((run_dir / "eval" / "test.json").read_text())
        summary = json.loads((run_dir / "train_summary.json").read_text())
        rows.append({"preset": name, "train": summary, "train_wall_seconds": wall, "eval": report["results"]})
    meta = {"command": " ".join(sys.argv), "machine": platform.platform(), "processor": platform.processor(),
            "python": platform.python_version()}
    try:
        import torch

        meta["torch"] = torch.__version__
        meta["threads"] = torch.get_num_threads()
    except ImportError:
        pass
    (out / "results.json").write_text(json.dumps({"meta": meta, "rows": rows}, indent=2) + "\n")
    lines = ["| preset | steps | test PSNR (dB) | SSIM | samples/ray | render s/image | peak memory (MB) | train rays/s |",
             "|---|---|---|---|---|---|---|---|"]
    for r in rows:
        e, tr = r["eval"], r["train"]
        lines.append(f"| {r['preset']} | {tr['steps']} | {e['psnr']:.2f} | {e['ssim']:.4f} | {e['samples_per_ray']:.1f} | "
                     f"{e['render_seconds_per_image']:.3f} | {e['peak_memory_mb']:.0f} | {tr['rays_per_second']:.0f} |")
    views = rows[0]["eval"]["n_views"] if rows else 0
    lines.append(f"\n{views} test views; {meta['machine']}, torch {meta.get('torch')}, {meta.get('threads')} threads.")
    table = "\n".join(lines)
    (out / "results.md").write_text(table + "\n")
    print(table)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
