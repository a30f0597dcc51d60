"""Does this checkout train the same model as another one, step for step? For a refactor that should
change no number: the same preset, data, seed and step count are trained by both checkouts, and the
final checkpoints are compared tensor by tensor (0.0: bit-identical).

    python benchmarks/training_equivalence.py --other-src OLD/src --data DATA --preset ngp-occ \
        --steps 400 [--mlp-backend torch] [--downscale 4] --output FILE

``--mlp-backend`` sets this checkout's ``model.ngp.mlp_backend``: "torch" is the nn.Sequential
reference that checkouts before the fused MLP ran, so a difference that remains is not the fused
kernel's rounding. The other checkout trains with its own defaults.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

PATCHED_TRAIN = r"""
import sys
import ppo_nerf.configs as configs
from ppo_nerf.cli import main
preset = configs.preset
def with_backend(name):
    cfg = preset(name)
    cfg.model.ngp.mlp_backend = sys.argv[1]
    return cfg
configs.preset = with_backend
raise SystemExit(main(sys.argv[2:]))
"""


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--other-src", required=True, help="the src/ folder of the checkout to compare with")
    ap.add_argument("--data", required=True)
    ap.add_argument("--preset", default="ngp-occ")
    ap.add_argument("--steps", type=int, default=400)
    ap.add_argument("--downscale", type=int, default=4)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--mlp-backend", default=None, choices=["auto", "cpp", "fused", "torch"])
    ap.add_argument("--output", type=Path, required=True)
    a = ap.parse_args()
    import torch

    from ppo_nerf.pipeline import load_run

    here = str(Path(__file__).resolve().parents[1] / "src")
    train = ["train", "--data", a.data, "--preset", a.preset, "--max-steps", str(a.steps), "--seed", str(a.seed),
             "--downscale", str(a.downscale), "--device", "cpu"]
    with tempfile.TemporaryDirectory() as tmp:
        runs = {side: Path(tmp) / side for side in ("this", "other")}
        script = Path(tmp) / "train.py"
        script.write_text(PATCHED_TRAIN)
        this = [str(script), a.mlp_backend] if a.mlp_backend else ["-m", "ppo_nerf"]
        for side, src, cmd in (("this", here, this), ("other", a.other_src, ["-m", "ppo_nerf"])):
            subprocess.run([sys.executable, *cmd, *train, "--output", str(runs[side])], check=True,
                           env={**os.environ, "PYTHONPATH": src}, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
        (_, m1, s1, _), (_, m2, s2, _) = (load_run(runs[s], torch.device("cpu")) for s in ("this", "other"))
        d1, d2 = m1.state_dict(), m2.state_dict()
        if d1.keys() != d2.keys():
            raise SystemExit(f"the two models' state differs in names: {sorted(set(d1) ^ set(d2))[:5]}")
        diff = {k: float((d1[k].float() - d2[k].float()).abs().max()) for k in d1}
    report = {"command": "python benchmarks/training_equivalence.py " + " ".join(
                  f"--{k.replace('_', '-')} {v}" for k, v in vars(a).items() if v is not None and k not in ("output", "data", "other_src"))
              + " --other-src OTHER/src --data DATA --output FILE",
              "steps": [s1, s2], "tensors": len(diff), "max_abs_difference": max(diff.values()),
              "bit_identical": all(v == 0.0 for v in diff.values()),
              "largest": sorted(diff.items(), key=lambda kv: -kv[1])[:5]}
    a.output.write_text(json.dumps(report, indent=1) + "\n")
    print(json.dumps(report))


if __name__ == "__main__":
    main()
