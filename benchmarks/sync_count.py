"""Host syncs per training step on CUDA: a few steps under ``torch.cuda.set_sync_debug_mode("warn")``.

Every operation that makes the CPU wait for the GPU (``.item()``, ``bool(tensor)``, a
``nonzero``, a copy to the host) raises a warning in that mode; this counts them per step, and
names the source lines that caused most of them, so the host-sync work (issue 25, part 1) has a
number to lower. Warm-up steps first (the first steps allocate, choose kernels and compile), then
``--steps`` counted ones. Used by benchmarks/gpu_smoke.sh.

    python benchmarks/sync_count.py --data ../shared/data/lego --preset ngp-occ --device cuda --output syncs.json

On a device that is not CUDA the steps run (a check that the script works) and the counts are null.
"""

from __future__ import annotations

import argparse
import collections
import json
import sys
import tempfile
import warnings
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "src"))  # run from a checkout without install

from ppo_nerf.configs import preset  # noqa: E402
from ppo_nerf.engine import distributed  # noqa: E402
from ppo_nerf.engine.trainer import Trainer  # noqa: E402


def counted_step(trainer: Trainer, cuda: bool) -> tuple[int, collections.Counter]:
    """One training step; on CUDA, the sync warnings it raised and the source lines that raised them."""
    if not cuda:
        trainer.train_step()
        return 0, collections.Counter()
    torch.cuda.synchronize()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        torch.cuda.set_sync_debug_mode("warn")
        try:
            trainer.train_step()
        finally:
            torch.cuda.set_sync_debug_mode(0)
    syncs = [w for w in caught if "synchroniz" in str(w.message).lower()]
    return len(syncs), collections.Counter(f"{Path(w.filename).name}:{w.lineno}" for w in syncs)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--data", required=True, help="dataset folder")
    ap.add_argument("--preset", default="ngp-occ")
    ap.add_argument("--downscale", type=int, default=4)
    ap.add_argument("--device", default="cuda")
    ap.add_argument("--warmup", type=int, default=20, help="uncounted steps first")
    ap.add_argument("--steps", type=int, default=10, help="counted steps")
    ap.add_argument("--output", required=True, help="JSON to write")
    args = ap.parse_args(argv)
    cfg = preset(args.preset)
    cfg.data, cfg.downscale, cfg.device = args.data, args.downscale, args.device
    cfg.train.max_steps = args.warmup + args.steps
    cfg.train.val_every_seconds = 1e9
    with tempfile.TemporaryDirectory() as run, distributed.session(args.device) as (world, device):
        trainer = Trainer(cfg, Path(run), world, device, quiet=True, resume=False)
        for _ in range(args.warmup):
            trainer.train_step()
        cuda = device.type == "cuda"
        counts, sites = [], collections.Counter()
        for _ in range(args.steps):
            n, where = counted_step(trainer, cuda)
            counts.append(n)
            sites.update(where)
        trainer.log.close()
    out = {"preset": args.preset, "device": str(device), "torch": torch.__version__,
           "warmup_steps": args.warmup, "steps": args.steps,
           "syncs_per_step": counts if cuda else None,
           "mean_syncs_per_step": sum(counts) / len(counts) if cuda and counts else None,
           "top_sites": sites.most_common(15) if cuda else None,
           "note": None if cuda else f"{device.type}: no CUDA syncs to count (the steps ran)"}
    Path(args.output).parent.mkdir(parents=True, exist_ok=True)
    Path(args.output).write_text(json.dumps(out, indent=1) + "\n")
    print(f"{args.preset} on {device}: " + (f"{out['mean_syncs_per_step']:.1f} host syncs per step "
                                            f"(steps: {counts})" if cuda else out["note"]))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
