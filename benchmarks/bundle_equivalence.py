"""Do two versions of the code export and read back the same bundles? For a change of the bundle's
format that should change no pixel: each run is exported (q8 and f16) by this checkout and by another
one (``--other-src``, that checkout's src/ folder), and each bundle is rendered in every mode the
bundle offers by the reader of the code that wrote it.

    python benchmarks/bundle_equivalence.py --runs RUN [RUN ...] --other-src OLD/src --output FILE

Reports, per bundle: weights.bin byte-identical or not, the manifests' keys that differ, and per mode
the largest difference between the two renders (0.0: bit-equal) of a 24x24 view from the bundle's
default camera.
"""

from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import tempfile
from pathlib import Path

RENDER = r"""
import json, sys, torch
from pathlib import Path
from ppo_nerf.data.cameras import Cameras
from ppo_nerf.eval.render import render_view
from ppo_nerf.web.bundle import load_bundle
bundle, out = Path(sys.argv[1]), Path(sys.argv[2])
m = json.loads((bundle / "manifest.json").read_text())
cam, side = m["camera"], 24
f = cam["focal"] * side / cam["width"]
views = Cameras(c2w=torch.tensor(cam["c2w"], dtype=torch.float32).reshape(1, 4, 4), fx=torch.tensor([f]),
                fy=torch.tensor([f]), cx=torch.tensor([side / 2]), cy=torch.tensor([side / 2]), width=side, height=side)
images = {}
for mode in m["sampler"]["modes"]:
    _, model = load_bundle(bundle, mode)
    res = render_view(model, views, 0, model.space, torch.tensor(m["scene"]["background"]))
    images[mode] = {k: v for k, v in res.items() if torch.is_tensor(v)}
torch.save(images, out)
"""


def run(src: str, args: list[str]) -> None:
    env = {**os.environ, "PYTHONPATH": src}
    subprocess.run([sys.executable, *args], env=env, check=True, stdout=subprocess.DEVNULL)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", nargs="+", type=Path, required=True, help="trained runs to export")
    ap.add_argument("--other-src", required=True, help="the src/ folder of the checkout to compare with")
    ap.add_argument("--output", type=Path, required=True, help="JSON report")
    a = ap.parse_args()
    import torch

    here = str(Path(__file__).resolve().parents[1] / "src")
    rows = []
    with tempfile.TemporaryDirectory() as tmp:
        script = Path(tmp) / "render.py"
        script.write_text(RENDER)
        for r in a.runs:
            for precision in ("q8", "f16"):
                out = {}
                for side, src in (("this", here), ("other", a.other_src)):
                    b = Path(tmp) / f"{side}_{r.name}_{precision}"
                    run(src, ["-m", "ppo_nerf", "export", "--run", str(r), "--output", str(b), "--precision", precision])
                    run(src, [str(script), str(b), str(b) + ".pt"])
                    out[side] = (b, json.loads((b / "manifest.json").read_text()), torch.load(str(b) + ".pt"))
                (b1, m1, i1), (b2, m2, i2) = out["this"], out["other"]
                modes = {mode: max(float((i1[mode][k] - i2[mode][k]).abs().max()) for k in i1[mode])
                         for mode in i1}
                rows.append({"run": r.name, "precision": precision,
                             "weights_identical": (b1 / "weights.bin").read_bytes() == (b2 / "weights.bin").read_bytes(),
                             "manifest_keys_differ": sorted(k for k in set(m1) | set(m2) if m1.get(k) != m2.get(k)),
                             "max_render_difference": modes})
                print(json.dumps(rows[-1]))
    report = {"command": "python benchmarks/bundle_equivalence.py --runs RUN ... --other-src OTHER/src --output FILE",
              "bundles": rows, "all_weights_identical": all(x["weights_identical"] for x in rows),
              "all_renders_bit_equal": all(v == 0.0 for x in rows for v in x["max_render_difference"].values())}
    a.output.write_text(json.dumps(report, indent=1) + "\n")
    print(f"weights identical: {report['all_weights_identical']}; renders bit-equal: {report['all_renders_bit_equal']}")


if __name__ == "__main__":
    main()
