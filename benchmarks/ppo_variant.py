"""Train one preset on lego at --downscale 4 with config overrides, evaluate it, print one line.

The driver of the PPO study in docs/ppo.md:

    python benchmarks/ppo_variant.py ppo-nerf outputs/ppo-cost3 300 model.sampler.ppo.cost=3.0

Arguments: preset, run folder, seconds of training, then any number of dotted.path=value
overrides of the preset's RunConfig (the value takes the type of the default; True, False or None
where the default is None). The data folder is $PPO_NERF_DATA/lego, else ../shared/data/lego beside
the project; ``data=DIR downscale=1`` trains another scene, e.g. the bounded baseline of the room:

    python benchmarks/ppo_variant.py ngp-occ outputs/room-bounded 300 data=ROOM downscale=1 model.unbounded=False
"""

from __future__ import annotations

import os
import sys
from pathlib import Path

from ppo_nerf.configs import preset
from ppo_nerf.engine.trainer import train
from ppo_nerf.eval.evaluate import evaluate


def lego_path() -> Path:
    if "PPO_NERF_DATA" in os.environ:
        return Path(os.environ["PPO_NERF_DATA"]) / "lego"
    return Path(__file__).resolve().parents[2] / "shared" / "data" / "lego"


def apply_override(cfg, assignment: str) -> None:
    key, value = assignment.split("=", 1)
    *path, leaf = key.split(".")
    obj = cfg
    for name in path:
        obj = getattr(obj, name)
    old = getattr(obj, leaf)
    if old is None or isinstance(old, bool):  # an Optional (None: chosen at training time) or a flag
        parsed = {"True": True, "False": False, "None": None}.get(value, value)
    else:
        parsed = type(old)(value)
    setattr(obj, leaf, parsed)


def main() -> int:
    name, out, seconds, *overrides = sys.argv[1:]
    cfg = preset(name)
    cfg.data, cfg.downscale, cfg.device = str(lego_path()), 4, "cpu"
    cfg.train.max_steps, cfg.train.max_time = 10 ** 9, float(seconds)
    for o in overrides:
        apply_override(cfg, o)
    train(cfg, Path(out), quiet=True)
    r = evaluate(Path(out), Path(out) / "eval" / "test.json", device="cpu", quiet=True)["results"]
    print(f"{name} {' '.join(overrides) or '(defaults)'}: test PSNR {r['psnr']:.2f} dB, SSIM {r['ssim']:.4f}, "
          f"{r['samples_per_ray']:.2f} samples/ray, {r['render_seconds_per_image']:.3f} s/image")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
