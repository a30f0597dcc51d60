"""What checkpoints by time cost a training run: one `ppo-nerf train` on lego under a time budget,
with the default checkpoint interval (60 s) or the one given, and the write seconds and their share
of the training from its train_summary.json. Writes the JSON given with ``--out``.

    python benchmarks/checkpoint_cost.py --data ../shared/data/lego --preset ngp-occ --max-time 300 \\
        --out docs/results/checkpoint_cost_lego_300s.json
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
from pathlib import Path

from ppo_nerf.cli import main as cli


def cpu_model() -> str:
    info = Path("/proc/cpuinfo")
    for line in info.read_text().splitlines() if info.is_file() else []:
        if line.startswith("model name"):
            return line.split(":", 1)[1].strip()
    return "unknown CPU"


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--data", type=Path, required=True)
    ap.add_argument("--preset", default="ngp-occ")
    ap.add_argument("--downscale", type=int, default=4)
    ap.add_argument("--max-time", type=float, default=300.0)
    ap.add_argument("--checkpoint-seconds", type=float, default=60.0)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        run = Path(tmp) / "run"
        code = cli(["train", "--data", str(args.data), "--preset", args.preset, "--downscale", str(args.downscale),
                    "--max-time", str(args.max_time), "--checkpoint-seconds", str(args.checkpoint_seconds),
                    "--seed", str(args.seed), "--device", "cpu", "--output", str(run)])
        if code != 0:
            return code
        summary = json.loads((run / "train_summary.json").read_text())
        writes = [json.loads(line) for line in (run / "train_log.jsonl").read_text().splitlines() if '"checkpoint"' in line]
        writes = [w for w in writes if "write_seconds" in w]
    report = {"command": "python " + " ".join(sys.argv), "preset": args.preset, "seed": args.seed,
              "max_time": args.max_time, "checkpoint_seconds_interval": args.checkpoint_seconds,
              "steps": summary["steps"], "train_seconds": summary["train_seconds"],
              "rays_per_second": summary["rays_per_second"], "final_val_psnr": summary["final_val_psnr"],
              "checkpoints_written": summary["checkpoints_written"],
              "checkpoint_write_seconds": summary["checkpoint_seconds"], "checkpoint_share": summary["checkpoint_share"],
              "final_checkpoint_seconds": summary["final_checkpoint_seconds"],
              "writes": [{k: w[k] for k in ("step", "time", "write_seconds", "final")} for w in writes],
              "machine": f"{cpu_model()}, {os.cpu_count()} CPUs"}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps({k: report[k] for k in ("steps", "checkpoints_written", "checkpoint_write_seconds",
                                             "checkpoint_share", "final_val_psnr")}))
    return 0


if __name__ == "__main__":
    sys.exit(main())
